"""Where a compiled kernel spends its time, instruction by instruction (Linux ``perf``).

numba's machine code carries no symbols ``perf report`` can name, but the running process
knows where each compiled kernel starts.  This script runs one call of the benchmark scene in
a loop in a child process, which dumps its kernel's machine code and address; ``perf record
-e cpu-clock`` samples the child meanwhile; the samples are then laid on the code's
disassembly (``objdump``): the hottest 512-byte regions of the kernel, and the hottest
instructions with their neighbours.  A stall shows on the instruction after the one that
waits (a load that misses the cache shows on its first use).

Calls (the benchmark scene of ``_common``: a 256x256 relief into a 256x256 view, one
thread): ``mesh``, ``splat``, ``raymarch`` (``render(method=...)``) and ``warp_frame``
(the RGB-D scene of ``rgbd.py``).

Run: ``python benchmarks/kernel_profile.py mesh [--seconds 6] [--out PATH]``; prints the
tables and writes ``benchmarks/results/kernel_profile_<call>.json`` (not kept in git: the
offsets are this build's).  Needs ``perf`` and
``objdump`` on the path, and a kernel setting that lets this user sample its own processes
(``kernel.perf_event_paranoid`` <= 2); it says so and exits 2 where they are missing.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

KERNELS = {"mesh": ("reliefops.engines.mesh_cpu", "_render_mesh"),
           "splat": ("reliefops.engines.splat_cpu", "_render_splat"),
           "raymarch": ("reliefops.engines.raymarch_cpu", "_march_rays"),
           "warp_frame": ("reliefops.engines.warp_cpu", "_warp")}
_DUMP_BYTES = 262_144  # the kernels' code is 40-120 kB; samples past it are counted apart
_REGION = 512


def _call(name: str):
    import _common as C
    import torch

    import reliefops as ro

    torch.set_num_threads(1)
    if name == "warp_frame":
        import numpy as np
        import rgbd as G

        tex, frame, src_cam, dst_cam = G.scene_256()
        src = G.source_frame(ro.render(tex, frame, src_cam))
        pose = G.pose(dst_cam) @ np.linalg.inv(G.pose(src_cam))
        return G.ours_call(src, src_cam.K[:1].float(), torch.from_numpy(pose).float()[None],
                           tuple(dst_cam.size))
    tex, frame, cam = C.bench_texture(256), C.bench_frame(), C.bench_camera(256)
    return lambda: ro.render(tex, frame, cam, method=name)


def child(name: str, folder: Path, seconds: float) -> None:
    """Warm the call, dump its kernel's code, then run it for ``seconds``."""
    import importlib

    call = _call(name)
    for _ in range(10):
        call()
    module, function = KERNELS[name]
    dispatcher = getattr(importlib.import_module(module), function)
    result = next(iter(dispatcher.overloads.values()))
    address = result.library.get_pointer_to_function(result.fndesc.llvm_func_name)
    (folder / "code.bin").write_bytes(bytes((ctypes.c_char * _DUMP_BYTES).from_address(address)))
    started, calls = time.perf_counter(), 0
    (folder / "ready.json").write_text(json.dumps({"pid": os.getpid(), "address": address}))
    while time.perf_counter() - started < seconds:
        call()
        calls += 1
    (folder / "done.json").write_text(json.dumps(
        {"ms_per_call": (time.perf_counter() - started) / max(calls, 1) * 1e3}))


def _fail(message: str):
    print(f"kernel_profile: {message}", file=sys.stderr)
    raise SystemExit(2)


def _disassembly(code: Path, address: int) -> dict[int, str]:
    text = subprocess.run(["objdump", "-D", "-b", "binary", "-mi386:x86-64",
                           f"--adjust-vma={address:#x}", str(code)], capture_output=True,
                          text=True, check=True).stdout
    instructions = {}
    for line in text.splitlines():
        head, sep, rest = line.partition(":")
        try:
            at = int(head.strip(), 16)
        except ValueError:
            continue
        fields = rest.split("\t")
        if sep and len(fields) >= 3:  # address, bytes, instruction (not a bytes-only line)
            instructions[at] = fields[-1].strip()
    return instructions


def profile(name: str, seconds: float) -> dict:
    missing = [tool for tool in ("perf", "objdump") if shutil.which(tool) is None]
    if missing:
        _fail(f"{', '.join(missing)} not found on the path; install linux-perf / binutils")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        proc = subprocess.Popen([sys.executable, __file__, name, "--child", str(folder),
                                 "--seconds", str(seconds + 4)])
        while not (folder / "ready.json").exists():
            if proc.poll() is not None:
                _fail(f"the {name} call failed (exit {proc.returncode})")
            time.sleep(0.2)
        ready = json.loads((folder / "ready.json").read_text())
        time.sleep(1.0)
        record = subprocess.run(["perf", "record", "-e", "cpu-clock", "-F", "5000", "-o",
                                 str(folder / "perf.data"), "-p", str(ready["pid"]), "--",
                                 "sleep", str(seconds)], capture_output=True, text=True)
        proc.wait()
        if record.returncode != 0:
            _fail("perf record failed (is kernel.perf_event_paranoid above 2?): "
                  f"{record.stderr.strip()[-300:]}")
        script = subprocess.run(["perf", "script", "-i", str(folder / "perf.data"), "-F",
                                 "ip,dso"], capture_output=True, text=True).stdout
        done = json.loads((folder / "done.json").read_text())
        instructions = _disassembly(folder / "code.bin", ready["address"])
    address = ready["address"]
    samples: collections.Counter = collections.Counter()
    total = 0
    for line in script.splitlines():
        parts = line.split()
        if not parts:
            continue
        total += 1
        try:
            ip = int(parts[0], 16)
        except ValueError:
            continue
        samples[ip] += 1
    inside = {ip: n for ip, n in samples.items() if address <= ip < address + _DUMP_BYTES}
    regions: collections.Counter = collections.Counter()
    for ip, n in inside.items():
        regions[(ip - address) // _REGION * _REGION] += n
    hottest = []
    for ip, n in sorted(inside.items(), key=lambda item: -item[1])[:12]:
        neighbours = [(at - address, instructions[at]) for at in sorted(instructions)
                      if ip - 24 <= at <= ip + 8]
        hottest.append({"offset": ip - address, "share": n / max(total, 1),
                        "instruction": instructions.get(ip, "?"), "around": neighbours})
    return {"benchmark": "kernel_profile", "call": name, "kernel": ".".join(KERNELS[name]),
            "seconds": seconds, "samples": total, "in_kernel": sum(inside.values()) / max(total, 1),
            "ms_per_call": done["ms_per_call"],
            "regions": [{"offset": offset, "share": n / max(total, 1)}
                        for offset, n in regions.most_common(16)],
            "hottest": hottest}


def report(result: dict) -> str:
    import _common as C

    lines = [f"### {result['kernel']}: {result['samples']} samples, "
             f"{100 * result['in_kernel']:.1f} % in the kernel, "
             f"{result['ms_per_call']:.2f} ms per call", "",
             C.table([[f"{r['offset']}-{r['offset'] + _REGION - 1}", f"{100 * r['share']:.1f}"]
                      for r in result["regions"]], ["code bytes", "% of samples"]), "",
             "hottest instructions (the sample lands after the one that waits):", ""]
    for hot in result["hottest"][:6]:
        lines.append(f"- {hot['offset']}: {100 * hot['share']:.2f} %  {hot['instruction']}")
        lines += [f"      {offset:6d}  {text}" for offset, text in hot["around"]]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("call", choices=sorted(KERNELS))
    parser.add_argument("--seconds", type=float, default=6.0)
    parser.add_argument("--out", default=None)
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        child(args.call, Path(args.child), args.seconds)
        return 0
    result = profile(args.call, args.seconds)
    print(report(result))
    import _common as C

    path = C.write_json(f"kernel_profile_{args.call}", result, args.out)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
