"""The fuzz cases of issue 14, shared by the suite (``tests/fuzz/test_fuzz_*.py``, bounded by
the hypothesis profile) and ``benchmarks/hardening.py`` (larger counts, the table).

Every generator is a function of a :class:`random.Random` (hypothesis draws it in the tests,
with ``st.randoms()``, so the CI profile is derandomised and failures shrink to a seed; the
benchmark seeds its own), and every case ends in an :class:`Outcome`:

* **clean**: the call returned, or raised one of the documented errors (:data:`DOCUMENTED`:
  ``ReliefValueError``, ``ReliefTypeError``, ``ReliefIOError``, the scene parser's
  ``SceneError``) with a one-line message;
* **bad**: anything else: another exception from inside, a multi-line message, a hang past
  the deadline, a crash of the process (file loads run in a worker process, so a segfault is
  counted, not suffered), a line printed to stderr by native code, or a file left under a
  final name (or a temporary beside it) by a write that failed.

Categories: ``scene-trees`` (random TOML trees), ``scene-mutations`` (byte and line
mutations of the documented examples), ``files`` (every loader on mutated EXR / PNG / TIFF
files written by reliefops), ``ops`` (every public op on bad arguments).
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing
import os
import random
import re
import signal
import tempfile
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent.parent
CATEGORIES = ("scene-trees", "scene-mutations", "files", "ops")
# Per call; a hang is a case that runs past it.
DEADLINE_S = 20.0


def fuzz_settings(scale: float = 1.0):
    """The hypothesis settings of a fuzz test: the "fuzz-ci" profile (or "fuzz-long" under
    ``HYPOTHESIS_PROFILE=long``, registered in tests/conftest.py) with ``max_examples``
    scaled by ``scale`` (a cheap case runs more often than an expensive one)."""
    from hypothesis import HealthCheck, settings

    name = "fuzz-long" if os.environ.get("HYPOTHESIS_PROFILE") == "long" else "fuzz-ci"
    profile = settings.get_profile(name)
    return settings(profile, max_examples=max(1, int(profile.max_examples * scale)),
                    suppress_health_check=[HealthCheck.too_slow])


@dataclass
class Outcome:
    """How one case ended: ``clean`` or not, and what happened (for the report)."""

    clean: bool
    detail: str

    def __bool__(self) -> bool:
        return self.clean


def documented_errors() -> tuple[type[BaseException], ...]:
    from reliefops import ReliefTypeError, ReliefValueError
    from reliefops.app.scene import SceneError
    from reliefops.io import ReliefIOError

    return (ReliefValueError, ReliefTypeError, ReliefIOError, SceneError)


class Hang(Exception):
    """A case ran past :data:`DEADLINE_S`."""


@contextlib.contextmanager
def deadline(seconds: float = DEADLINE_S) -> Iterator[None]:
    """Raise :class:`Hang` in the block after ``seconds`` (main thread, Python code; native
    loops are caught at their next return to Python, and file loads by the worker's
    timeout)."""
    if seconds is None or not hasattr(signal, "SIGALRM"):
        yield
        return

    def on_alarm(signum, frame):
        raise Hang(f"ran past the {seconds:g} s deadline")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def classify(call: Callable[[], object],
             allowed: tuple[type[BaseException], ...] | None = None) -> Outcome:
    """Run ``call`` and judge the result by the invariant (``allowed``: the documented
    errors of the call, default :func:`documented_errors`)."""
    allowed = allowed or documented_errors()
    try:
        with deadline():
            call()
    except allowed as err:
        # DatasetError reports every problem at once, one line each (docs/dataset.md)
        lines = getattr(err, "errors", None) or [str(err)]
        if any("\n" in str(line) for line in lines):
            message = str(err)
            return Outcome(False, f"{type(err).__name__} on several lines: {message[:300]!r}")
        if not str(err).strip():
            return Outcome(False, f"{type(err).__name__} with an empty message")
        return Outcome(True, type(err).__name__)
    except Hang as err:
        return Outcome(False, f"hang: {err}")
    except Exception as err:  # noqa: BLE001 - the invariant is about every other exception
        where = traceback.extract_tb(err.__traceback__)[-1]
        return Outcome(False, f"{type(err).__name__}: {str(err)[:200]} "
                              f"(at {Path(where.filename).name}:{where.lineno})")
    return Outcome(True, "ok")


# -- scene files: random TOML trees ---------------------------------------------------------

# Files the trees may name: they exist beside the scene (parse_scene checks existence only).
SCENE_FILES = ("wall.exr", "brick_color.png", "brick_height.png", "brick_normal.png",
               "sky_latlong.exr", "demo_relief_texture.exr", "demo_object.exr", "mask.png")


def scene_keys():
    from reliefops.app import scene as S

    return {"top": sorted(S._TOP_KEYS), "output": sorted(S._OUTPUT_KEYS),
            "render": sorted(S._RENDER_KEYS), "relief": sorted(S._RELIEF_KEYS),
            "frame": sorted(S._FRAME_KEYS), "quad": sorted(S._QUAD_KEYS),
            "object": sorted(S._OBJECT_KEYS), "camera": sorted(S._CAMERA_KEYS),
            "orbit": sorted(S._ORBIT_KEYS), "light": sorted(S._LIGHT_KEYS),
            "environment": sorted(S._ENV_KEYS)}


_WORDS = ("mesh", "two_pass", "splat", "raymarch", "color", "lambert", "phong", "reflect",
          "per_pixel", "constant", "directional", "point", "demo", "sky", "hcross", "latlong",
          "faces", "png", "exr", "depth_png", "jpg", "environment", "float64", "float32",
          "torch", "opencv", "auto", "front", "back", "", " ", "a/../../x", "..", "{face}",
          "~nouser_xyz/a.png", "\u00e9\u4e2d", "a\tb", "renders", *SCENE_FILES)


_PATH_KEYS = {"file", "color", "displacement", "normal", "mask", "dir", "name"}
_PATHS = (*SCENE_FILES, "~nouser_xyz/a.png", "~/a.png", "a\0b.png", "", ".", "..", "/",
          "/dev/null", "/tmp", "env_{face}.png", "x" * 300, "a/../../x", "\u00e9.png",
          "wall.exr/", "C:\\wall.exr", " wall.exr")


def _leaf(rng: random.Random):
    kind = rng.randrange(9)
    if kind == 0:
        return rng.choice([0, 1, -1, 2, 3, 4, 8, 16, 48, 100, 2**31, -2**40, 2**62])
    if kind == 1:
        return rng.choice([0.0, -0.0, 0.5, 1.0, -1.0, 1e-300, 1e300, math.inf, -math.inf,
                           math.nan, 45.0, 179.9, 180.0, 1e-9])
    if kind == 2:
        return rng.choice([True, False])
    if kind == 3:
        return rng.choice(_WORDS)
    if kind == 4:
        return [rng.uniform(-3, 3) for _ in range(rng.choice([0, 1, 2, 3, 3, 3, 4]))]
    if kind == 5:
        return [[rng.uniform(-3, 3) for _ in range(rng.choice([2, 3, 3]))]
                for _ in range(rng.choice([2, 3, 3]))]
    if kind == 6:
        return rng.choice([[240, 320], [16, 16], [0, 16], [-4, 4], [16.5, 16], [16], [1, 2, 3]])
    if kind == 7:
        return [rng.choice(["png", "exr", "depth_png", "jpg", "tiff", 3])
                for _ in range(rng.randrange(4))]
    return "".join(rng.choice("abc/._-\\{}~ \u00e9") for _ in range(rng.randrange(8)))


def _table(rng: random.Random, keys: list[str], nested: dict[str, str], depth: int) -> dict:
    table = {}
    for _ in range(rng.randrange(6)):
        if rng.random() < 0.1:
            key = rng.choice(["bogus", "Size", "file ", ""])
        else:
            key = rng.choice(keys)
        if key in _PATH_KEYS and rng.random() < 0.6:
            table[key] = rng.choice(_PATHS)
        elif key in nested and depth < 2 and rng.random() < 0.7:
            table[key] = _table(rng, scene_keys()[nested[key]], {}, depth + 1)
        else:
            table[key] = _leaf(rng)
    return table


def random_scene_tree(rng: random.Random) -> dict:
    """A TOML tree shaped like a scene: known tables and keys (mostly), random values."""
    keys = scene_keys()
    tree: dict = {}
    for top in rng.sample(keys["top"], rng.randrange(len(keys["top"]) + 1)):
        if top in ("relief", "object", "camera", "light"):
            nested = {"relief": {"frame": "frame", "quad": "quad"},
                      "camera": {"orbit": "orbit"}}.get(top, {})
            tree[top] = [_table(rng, keys[top], nested, 1) for _ in range(rng.randrange(3))]
            if rng.random() < 0.1:
                tree[top] = _leaf(rng)  # a scalar where an array of tables belongs
        else:
            tree[top] = _table(rng, keys[top], {}, 1) if rng.random() > 0.1 else _leaf(rng)
    if rng.random() < 0.1:
        tree["extra"] = _leaf(rng)
    return tree


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key, ensure_ascii=False)


def toml_value(value) -> str:
    """``value`` as an inline TOML value (tables inline, floats with nan/inf)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(max(-2**63, min(2**63 - 1, value)))
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(type(value))


def toml_text(tree: dict) -> str:
    return "".join(f"{_toml_key(k)} = {toml_value(v)}\n" for k, v in tree.items())


def scene_folder(base: Path) -> Path:
    """A folder with the files the scenes name (empty files: the parser checks existence)."""
    base.mkdir(parents=True, exist_ok=True)
    for name in SCENE_FILES:
        (base / name).touch()
    return base


def _parse_in(folder: Path, text: str | bytes, parser: str = "scene") -> Outcome:
    from reliefops.app.dataset import parse_dataset
    from reliefops.app.scene import parse_scene

    path = folder / ("dataset.toml" if parser == "dataset" else "scene.toml")
    path.write_bytes(text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text)
    return classify(lambda: (parse_dataset if parser == "dataset" else parse_scene)(path))


def scene_tree_case(rng: random.Random, folder: Path) -> Outcome:
    return _parse_in(folder, toml_text(random_scene_tree(rng)))


# -- scene files: mutations of the documented examples ---------------------------------------

def documented_examples() -> list[tuple[str, str]]:
    """``(parser, text)``: the TOML blocks of docs/scene-file.md and examples/*.toml."""
    examples = []
    doc = (ROOT / "docs" / "scene-file.md").read_text(encoding="utf-8")
    for block in re.findall(r"```toml\n(.*?)```", doc, flags=re.S):
        examples.append(("scene", block))
    for path in sorted((ROOT / "examples").glob("*.toml")):
        examples.append(("dataset" if "dataset" in path.name else "scene",
                         path.read_text(encoding="utf-8")))
    return examples


def mutate_text(rng: random.Random, text: str) -> bytes:
    """One to three edits of a TOML text: lines dropped, duplicated or swapped, values
    replaced by other leaves, bytes flipped, truncation."""
    lines = text.splitlines()
    for _ in range(rng.randint(1, 3)):
        if not lines:
            break
        i = rng.randrange(len(lines))
        op = rng.randrange(6)
        if op == 0:
            del lines[i]
        elif op == 1:
            lines.insert(i, lines[i])
        elif op == 2:
            j = rng.randrange(len(lines))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == 3 and "=" in lines[i]:
            key = lines[i].split("=", 1)[0]
            value = rng.choice(_PATHS) if rng.random() < 0.3 else _leaf(rng)
            lines[i] = f"{key}= {toml_value(value)}"
        elif op == 4:
            lines[i] = re.sub(r"-?\d+(\.\d+)?", lambda m: toml_value(_leaf(rng))
                              if rng.random() < 0.5 else m.group(0), lines[i])
        else:
            lines[i] = lines[i][: rng.randrange(len(lines[i]) + 1)]
    data = bytearray("\n".join(lines).encode("utf-8"))
    if data and rng.random() < 0.2:
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    if data and rng.random() < 0.1:
        data = data[: rng.randrange(len(data))]
    return bytes(data)


def scene_mutation_case(rng: random.Random, folder: Path) -> Outcome:
    parser, text = rng.choice(documented_examples())
    return _parse_in(folder, mutate_text(rng, text), parser)


# -- files: byte-level mutations of files reliefops wrote --------------------------------------

LOADERS = ("load_relief", "load_image", "load_cubemap", "load_object", "describe",
           "load_render", "load_depth_png")


def write_seed_files(folder: Path) -> list[Path]:
    """Valid files of every kind reliefops writes, small: relief / object / render EXRs,
    8-bit PNG, depth PNG, cube-map cross PNG, 16-bit and float TIFF, lat-long EXR."""
    import reliefops as ro
    from reliefops import io

    folder.mkdir(parents=True, exist_ok=True)
    gen = torch.Generator().manual_seed(0)
    tex = ro.ReliefTexture(torch.rand(1, 3, 8, 8, generator=gen),
                           0.5 * torch.rand(1, 1, 8, 8, generator=gen),
                           normal=torch.nn.functional.normalize(
                               torch.rand(1, 3, 8, 8, generator=gen) + 0.1, dim=1),
                           mask=torch.rand(1, 1, 8, 8, generator=gen) > 0.2)
    frame = ro.ReliefFrame.from_quad([0.0, 0, 0], (1.0, 1.0), 0.2)
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]])
    cam = ro.Camera.look_at([0.2, -0.3, -2.0], [0.0, 0, 0], [0.0, -1, 0], K, (12, 12))
    result = ro.render(tex, frame, cam)
    plain = ro.ReliefTexture(tex.color, tex.displacement)
    obj = ro.ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), [plain] * 6)
    env = ro.CubeMap(torch.rand(1, 6, 3, 4, 4, generator=gen))
    image = np.random.default_rng(0).random((9, 7, 3))
    seeds = [io.save_relief(folder / "relief.exr", tex, frame),
             io.save_object(folder / "object.exr", obj),
             io.save_render(folder / "render.exr", result),
             io.write_image(folder / "image.png", image),
             io.save_depth_png(folder / "depth.png", result.depth),
             *io.save_cubemap(folder / "cross.png", env),
             io.write_image(folder / "image16.tif", image, bits=16),
             io.write_image(folder / "float.tif", image.astype(np.float32)),
             *io.save_cubemap(folder / "latlong.exr", env, layout="latlong")]
    return [Path(p) for p in seeds]


# 32-bit values that make headers claim absurd sizes, counts and offsets
_EDGE_WORDS = (0, 1, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 0xFFFF, 0x10000, 46341)


def mutate_bytes(rng: random.Random, data: bytes) -> bytes:
    """Truncation, bit flips, or a header edit (a 32-bit word or a run of bytes in the first
    512 replaced by an edge value or noise), one or two of them."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 2)):
        op = rng.randrange(4)
        if op == 0 and out:
            out = out[: rng.randrange(len(out))]
        elif op == 1 and out:
            for _ in range(rng.randint(1, 8)):
                out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
        elif op == 2 and len(out) >= 8:
            at = rng.randrange(min(len(out), 512) - 4)
            word = rng.choice(_EDGE_WORDS)
            out[at:at + 4] = word.to_bytes(4, rng.choice(["little", "big"]))
        elif out:
            at = rng.randrange(min(len(out), 512))
            run = rng.randint(1, 16)
            out[at:at + run] = bytes(rng.randrange(256) for _ in range(run))
    return bytes(out)


def _load(loader: str, path: str) -> None:
    from reliefops import io

    if loader == "__segfault__":  # the harness's own check that a crash is counted
        import ctypes

        ctypes.string_at(0)
    if loader == "load_cubemap":
        io.load_cubemap(path)
    elif loader == "describe":
        io.describe(path)
    else:
        getattr(io, loader)(path)


def _worker_main(connection, stderr_path: str) -> None:
    """The file-load worker: loads what it is sent, reports each outcome and whether native
    code printed to its stderr (fd 2 goes to ``stderr_path``)."""
    import resource

    # A header claiming a huge image must fail as an error, not take the machine with it.
    limit = 6 * 1024**3
    with contextlib.suppress(ValueError, OSError):
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    log = os.open(stderr_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    os.dup2(log, 2)
    import reliefops.io  # imported once, before the first case

    while True:
        try:
            request = connection.recv()
        except EOFError:
            return
        if request is None:
            return
        loader, path = request
        before = os.lseek(log, 0, os.SEEK_END)
        # a loader given a valid argument and a bad file: only ReliefIOError is documented
        outcome = classify(lambda loader=loader, path=path: _load(loader, path),
                           (reliefops.io.ReliefIOError,))
        after = os.lseek(log, 0, os.SEEK_END)
        if after > before:
            with open(stderr_path, "rb") as handle:
                handle.seek(before)
                printed = handle.read(after - before).decode("utf-8", "replace")
            outcome = Outcome(False, f"printed to stderr: {printed.strip()[:200]!r} "
                                     f"({outcome.detail})")
        connection.send((outcome.clean, outcome.detail))


class LoaderWorker:
    """A worker process for file loads: a crash (segfault, abort, out-of-memory kill) or a
    hang of a native decoder is counted as a bad case and the worker is restarted."""

    def __init__(self, timeout_s: float = DEADLINE_S) -> None:
        self.timeout_s = timeout_s
        self._context = multiprocessing.get_context("spawn")
        self._stderr = tempfile.NamedTemporaryFile(prefix="reliefops_fuzz_", suffix=".err",
                                                   delete=False)
        self._process = None
        self._start()

    def _start(self) -> None:
        parent, child = self._context.Pipe()
        self._process = self._context.Process(target=_worker_main,
                                              args=(child, self._stderr.name), daemon=True)
        self._process.start()
        child.close()
        self._connection = parent

    def load(self, loader: str, path: str | os.PathLike) -> Outcome:
        self._connection.send((loader, os.fspath(path)))
        if not self._connection.poll(self.timeout_s):
            self._process.kill()
            self._process.join()
            self._start()
            return Outcome(False, f"hang: {loader} ran past {self.timeout_s:g} s")
        try:
            clean, detail = self._connection.recv()
        except (EOFError, ConnectionResetError):
            self._process.join()
            code = self._process.exitcode
            self._start()
            return Outcome(False, f"crash: the worker died in {loader} (exit code {code})")
        return Outcome(clean, detail)

    def close(self) -> None:
        with contextlib.suppress(OSError, BrokenPipeError):
            self._connection.send(None)
        self._process.join(5)
        if self._process.is_alive():
            self._process.kill()
        with contextlib.suppress(OSError):
            os.unlink(self._stderr.name)


def file_case(rng: random.Random, seeds: list[Path], folder: Path,
              worker: LoaderWorker) -> list[tuple[str, Outcome]]:
    """One mutated file, loaded by every loader: ``(loader, outcome)`` each."""
    seed = rng.choice(seeds)
    mutated = folder / f"mutated{seed.suffix}"
    mutated.write_bytes(mutate_bytes(rng, seed.read_bytes()))
    return [(loader, worker.load(loader, mutated)) for loader in LOADERS]


# -- ops: every public op on bad arguments ----------------------------------------------------

def _valid():
    """Small valid arguments every op spec starts from (fresh each call)."""
    import reliefops as ro

    gen = torch.Generator().manual_seed(0)
    color = torch.rand(1, 3, 8, 8, generator=gen)
    disp = 0.5 * torch.rand(1, 1, 8, 8, generator=gen)
    tex = ro.ReliefTexture(color, disp)
    frame = ro.ReliefFrame.from_quad([0.0, 0, 0], (1.0, 1.0), 0.2)
    K = torch.tensor([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]])
    cam = ro.Camera.look_at([0.2, -0.3, -2.0], [0.0, 0, 0], [0.0, -1, 0], K, (12, 12))
    return {"color": color, "disp": disp, "tex": tex, "frame": frame, "K": K, "cam": cam,
            "light": ro.DirectionalLight([0.0, 0, -1], [1.0, 1, 1]),
            "env": ro.CubeMap(torch.rand(1, 6, 3, 4, 4, generator=gen)),
            "result": ro.render(tex, frame, cam)}


def op_specs(v: dict, folder: Path) -> dict[str, tuple[Callable, dict]]:
    """Every public op with valid keyword arguments: ``name -> (callable, kwargs)``."""
    import reliefops as ro
    from reliefops import io
    from reliefops.ops import cubemap as C
    from reliefops.ops import shading as Sh

    tex, frame, cam, K = v["tex"], v["frame"], v["cam"], v["K"]
    obj = ro.ReliefObject(torch.zeros(3), torch.ones(3), torch.eye(3), [tex] * 6)
    center = cam.center
    depth = torch.full((1, 1, 8, 8), 2.0)
    return {
        "ReliefTexture": (ro.ReliefTexture, {"color": v["color"], "displacement": v["disp"],
                                             "normal": None, "mask": None, "offset": None}),
        "ReliefFrame": (ro.ReliefFrame, {"origin": torch.zeros(3), "u_axis": torch.eye(3)[0],
                                         "v_axis": torch.eye(3)[1],
                                         "height": -0.2 * torch.eye(3)[2]}),
        "ReliefFrame.from_quad": (ro.ReliefFrame.from_quad, {
            "center": [0.0, 0, 0], "size": (1.0, 1.0), "height_scale": 0.2, "rotation": None}),
        "Camera": (ro.Camera, {"K": K, "R": cam.R, "t": cam.t, "size": (12, 12)}),
        "Camera.look_at": (ro.Camera.look_at, {"eye": [0.2, -0.3, -2.0], "target": [0.0, 0, 0],
                                               "up": [0.0, -1, 0], "K": K, "size": (12, 12)}),
        "Camera.from_opencv": (ro.Camera.from_opencv, {"K": K, "rvec": np.zeros(3),
                                                       "tvec": np.array([0, 0, 2.0]),
                                                       "size": (12, 12)}),
        "CubeMap": (ro.CubeMap, {"faces": v["env"].faces}),
        "CubeMap.from_latlong": (ro.CubeMap.from_latlong, {"image": torch.rand(1, 3, 8, 16),
                                                           "face_size": 4}),
        "DirectionalLight": (ro.DirectionalLight, {"direction": [0.0, 0, -1],
                                                   "color": [1.0, 1, 1]}),
        "PointLight": (ro.PointLight, {"position": [0.0, 0, -1], "color": [1.0, 1, 1],
                                       "attenuation": 0.0}),
        "render": (ro.render, {"tex": tex, "frame": frame, "cam": cam, "method": "mesh",
                               "shading": "lambert", "lights": v["light"], "margin": "auto",
                               "backend": "torch", "side": "front", "cull": "back",
                               "samples": 1, "eye": "per_pixel", "ambient": 0.1}),
        "render.reflect": (ro.render, {"tex": tex, "frame": frame, "cam": cam,
                                       "shading": "reflect", "env": v["env"],
                                       "reflectivity": 0.5, "fresnel": 0.1}),
        "render.method": (ro.render, {"tex": tex, "frame": frame, "cam": cam,
                                      "method": "two_pass", "margin": 2}),
        "visible_surface": (ro.visible_surface, {"tex": tex, "frame": frame, "cam": cam,
                                                 "method": "raymarch", "with_rays": True}),
        "render_object": (ro.render_object, {"obj": obj, "cam": ro.Camera.look_at(
            [0.5, -1.0, -4.0], [0.0, 0, 0], [0.0, -1, 0], K, (12, 12)), "method": "mesh",
            "face_select": "sampling"}),
        "warp_frame": (ro.warp_frame, {"color": v["color"], "depth": depth, "K": K,
                                       "src_to_dst": torch.eye(4), "size": (8, 8),
                                       "method": "mesh", "fill": None}),
        "offset_map": (ro.offset_map, {"tex": tex, "frame": frame, "camera_center": center,
                                       "method": "two_pass", "margin": "auto"}),
        "prewarp_constants": (ro.prewarp_constants, {"frame": frame, "camera_center": center,
                                                     "tex_size": (8, 8)}),
        "frame_coordinates": (ro.frame_coordinates, {"frame": frame, "camera_center": center,
                                                     "tex_size": (8, 8)}),
        "sample_texels": (ro.sample_texels, {"image": v["color"],
                                             "coords": torch.rand(1, 2, 4, 4) * 8,
                                             "backend": "torch"}),
        "ndc_depth": (ro.ndc_depth, {"z": depth, "near": 0.1, "far": 10.0}),
        "window_depth": (ro.window_depth, {"z": depth, "near": 0.1, "far": 10.0}),
        "camera_depth_from_ndc": (ro.camera_depth_from_ndc, {
            "ndc": torch.zeros(1, 1, 4, 4), "near": 0.1, "far": 10.0}),
        "composite": (ro.composite, {"result": v["result"],
                                     "scene_color": torch.rand(1, 3, 12, 12),
                                     "scene_depth": torch.full((1, 1, 12, 12), 3.0)}),
        "composite_results": (ro.composite_results, {"results": [v["result"], v["result"]]}),
        "sample_cubemap": (C.sample_cubemap, {"faces": v["env"].faces,
                                              "directions": torch.randn(1, 3, 4, 4)}),
        "decode_normal_map": (Sh.decode_normal_map, {"rgb": torch.rand(1, 3, 4, 4),
                                                     "convention": "opengl"}),
        "from_numpy_image": (io.from_numpy_image, {"image": np.zeros((4, 5, 3), np.uint8)}),
        "to_numpy_image": (io.to_numpy_image, {"image": torch.rand(1, 3, 4, 4),
                                               "dtype": np.uint8}),
        "write_image": (io.write_image, {"path": folder / "out.png",
                                         "image": np.zeros((4, 4, 3), np.float32)}),
        "save_relief": (io.save_relief, {"path": folder / "out.exr", "tex": tex,
                                         "frame": frame}),
        "save_render": (io.save_render, {"path": folder / "render.exr",
                                         "result": v["result"]}),
        "save_depth_png": (io.save_depth_png, {"path": folder / "depth.png",
                                               "depth": v["result"].depth, "scale": 1000.0}),
        "save_cubemap": (io.save_cubemap, {"path": folder / "env.png", "env": v["env"],
                                           "layout": "hcross"}),
    }


def bad_value(rng: random.Random, valid):
    """A value that is wrong for most arguments: another type, shape, dtype, a NaN, a
    negative size, an empty tensor..., or ``valid`` perturbed."""
    if valid is not None and rng.random() < 0.5:
        return perturb(rng, valid)
    pool = [
        lambda: None, lambda: True, lambda: "abc", lambda: b"x", lambda: 0, lambda: -1,
        lambda: 2.5, lambda: math.nan, lambda: math.inf, lambda: -math.inf, lambda: [],
        lambda: [1, 2], lambda: [[1.0]], lambda: {"a": 1}, lambda: object(), lambda: (0, 0),
        lambda: (-4, 8), lambda: (math.inf, 10), lambda: (8.5, 8), lambda: ("8", 8),
        lambda: torch.zeros(()), lambda: torch.zeros(3), lambda: torch.zeros(2, 3),
        lambda: torch.zeros(1, 3, 4, 4, dtype=torch.int32),
        lambda: torch.zeros(1, 3, 4, 4, dtype=torch.bool),
        lambda: torch.zeros(1, 3, 4, 4, dtype=torch.float16),
        lambda: torch.zeros(1, 3, 4, 4, dtype=torch.complex64),
        lambda: torch.full((1, 3, 8, 8), math.nan), lambda: torch.full((1, 1, 8, 8), math.inf),
        lambda: torch.zeros(0), lambda: torch.zeros(1, 3, 0, 8), lambda: torch.zeros(0, 3, 8, 8),
        lambda: torch.zeros(1, 3, 8, 8, device="meta"), lambda: np.zeros((8, 8, 3)),
        lambda: np.full((3, 3), np.nan), lambda: torch.eye(3) * 0, lambda: torch.eye(4) * 2,
        lambda: torch.zeros(1, 6, 3, 4, 5),
    ]
    return rng.choice(pool)()


def perturb(rng: random.Random, valid):
    """``valid`` made wrong in one way that keeps it close to right."""
    if isinstance(valid, torch.Tensor) and valid.is_floating_point():
        choices = [
            lambda: valid.double() if valid.dtype == torch.float32 else valid.float(),
            lambda: valid.to(torch.int64), lambda: valid[..., :-1] if valid.ndim else valid,
            lambda: valid[None], lambda: valid.reshape(-1),
            lambda: valid * math.nan, lambda: valid * 1e30, lambda: -valid,
            lambda: valid.flatten()[:0], lambda: valid.transpose(0, -1) if valid.ndim else valid,
            lambda: torch.cat([valid, valid]) if valid.ndim else valid,
            lambda: valid.clone().requires_grad_(True),
        ]
        return rng.choice(choices)()
    if isinstance(valid, bool):
        return rng.choice([None, "yes", 1, 0.5])
    if isinstance(valid, (int, float)):
        # no huge sizes: refusing those is the resource budget's work, and until it lands
        # they would take the machine's memory rather than test an argument check
        return rng.choice([-valid - 1, 0, math.nan, -math.inf, math.inf, str(valid), -1e30,
                           valid + 0.5, 65, None])
    if isinstance(valid, str):
        return rng.choice(["", valid.upper(), valid + "x", None, 3, "../" + valid])
    if isinstance(valid, tuple):
        return rng.choice([valid[:1], valid + valid[:1], tuple(-x for x in valid),
                           tuple(float("nan") for _ in valid), tuple(str(x) for x in valid),
                           tuple(0 for _ in valid)])
    if isinstance(valid, list):
        return rng.choice([valid[:1], valid * 2, [None] * len(valid), [], [math.nan] * 3])
    if isinstance(valid, np.ndarray):
        return rng.choice([valid.astype(np.int64), valid[..., :1], valid[None, None],
                           valid.astype(np.complex64), np.full(valid.shape, np.nan),
                           valid.astype(object)])
    if isinstance(valid, Path):
        return rng.choice([valid.parent, valid.with_suffix(".xyz"), valid / "x" / "y.png",
                           str(valid).encode(), None, 5])
    return bad_value(rng, None)


def _files_under(folder: Path) -> set[str]:
    return {p.name for p in folder.iterdir()} if folder.exists() else set()


def op_case(rng: random.Random, folder: Path) -> tuple[str, Outcome]:
    """One op called with one or two of its arguments replaced by bad values; a failed
    write must leave no file under its final name and no temporary beside it."""
    v = _valid()
    folder.mkdir(parents=True, exist_ok=True)
    specs = op_specs(v, folder)
    name = rng.choice(sorted(specs))
    fn, kwargs = specs[name]
    kwargs = dict(kwargs)
    for arg in rng.sample(sorted(kwargs), min(len(kwargs), rng.choice([1, 1, 1, 2]))):
        kwargs[arg] = bad_value(rng, kwargs[arg])
    for stale in folder.iterdir():  # a clean folder per case: what appears is this case's
        if stale.is_file():
            stale.unlink()
    before = _files_under(folder)
    raised = []

    def call():
        try:
            fn(**kwargs)
        except BaseException:
            raised.append(True)
            raise

    outcome = classify(call)
    if raised and outcome.clean:
        left = _files_under(folder) - before
        if left:
            outcome = Outcome(False, f"a failed write left {sorted(left)} ({outcome.detail})")
    return name, outcome


def run_category(category: str, count: int, seed: int, folder: Path,
                 worker: LoaderWorker | None = None) -> Iterator[tuple[str, Outcome]]:
    """``count`` cases of ``category`` from ``seed``: ``(label, outcome)`` per case (a file
    case yields one per loader)."""
    folder.mkdir(parents=True, exist_ok=True)
    if category == "files":
        seeds = write_seed_files(folder / "seeds")
    if category.startswith("scene"):
        scene_folder(folder / "scene")
    for k in range(count):
        rng = random.Random(seed * 1_000_003 + k)
        if category == "scene-trees":
            yield "parse_scene", scene_tree_case(rng, folder / "scene")
        elif category == "scene-mutations":
            yield "parse", scene_mutation_case(rng, folder / "scene")
        elif category == "files":
            yield from file_case(rng, seeds, folder / "seeds", worker)
        elif category == "ops":
            yield op_case(rng, folder / "ops")
        else:
            raise ValueError(category)
