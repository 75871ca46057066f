"""``trainer.precision=auto`` and ``model.channels_last=null``: the fast path measured on this machine, not fixed in
YAML.

The same code is 3.5× faster in bf16 on a CPU with AMX and 11× slower on one without, and NHWC
helps one model and slows another. So a probe decides, once per (machine, torch, model, input):

1. the kernels: one bf16 and one fp32 matmul. Where bf16 is not at least ``KERNEL_GATE`` × faster
   (no AMX or AVX-512 bf16, no tensor cores) bf16 cannot win, fp32 is kept and no bf16 step is ever
   timed: such a CPU pays one slow bf16 matmul (1–3 s), once;
2. each candidate path's gradients, in a child process, against plain fp32's (``check_paths``): a path
   whose gradients are not finite, disagree, or crash the child is never timed nor trained (on an AMD EPYC
   with AVX-512 bf16, torch 2.13's bf16 channels_last backward of a dilated conv gave NaN or a segfault);
3. one training step (forward + backward, on a copy of the model and the first ``CHECKED_IMAGES`` of a
   batch of the run's own images) in fp32 and in bf16 autocast, each in both memory layouts; bf16 is kept
   only when it is ``CLEARLY_FASTER`` and the model's bf16 check passed (``model.bf16_checked``: bf16 and
   fp32 final metrics agree within seed spread, ``reports/bench/precision.md``);
4. the chosen precision's two layouts again on the whole batch, whose size is the one the schedule trains
   the most images at (``probe_batch_size``).

The answer is cached as JSON under ``<trainer.cache_dir>/probes`` and logged on every run as tags
(``precision.chosen``, ``precision.probe``, ``channels_last.chosen``).
"""
from __future__ import annotations

import copy
import hashlib
import json
import logging
import os
import pickle
import platform
import selectors
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from depthbench.errors import DepthbenchError
from depthbench.safe_io import atomic_write
from depthbench.models import has_frozen_stems

__all__ = ["Choice", "CHECKED_IMAGES", "path_name", "probe_batch_size", "cpu_name", "cpu_flags", "machine", "resolve",
           "choose", "decide", "slowdown", "best_seconds",
           "check_paths", "time_step"]

log = logging.getLogger(__name__)
# bf16 matmul must beat fp32 by this much before a bf16 step is worth timing. Low on purpose: it only spares CPUs
# without bf16 hardware (0.01× here) the slow bf16 steps; on a busy AMX VM the matmul ratio swung from 4.5× to 1.5×
# while a pure bf16 step stayed 3.9× faster than fp32's, so the step timing decides
KERNEL_GATE = 1.2
CLEARLY_FASTER = 1.3  # a bf16 step must beat fp32 by this much to be chosen (rounding costs something)
LAYOUT_GAIN = 1.05  # NHWC must beat NCHW by this much (a tie keeps the plain layout)
SLOWDOWN_WARNING = 1.5  # an explicit choice this much slower than the other precision gets a warning
# a path's gradient must point where plain fp32's does: bf16 autocast gives 0.976–0.998 on Model 1 (tiny to full
# inputs), a broken kernel NaN or noise
AGREEMENT = 0.9
# the gradient check's batch: the probe batch's first images. A broken kernel showed at every size tried (1-4
# images at the tests' sizes, 4 and 32 at full size), and the child's five steps at batch 32 took ~10 s of Model 1's
CHECKED_IMAGES = 4
# a path's check (two steps on CHECKED_IMAGES images) that gives no answer this long has hung (a deadlocked kernel):
# its child is killed. Generous: a CPU without bf16 hardware takes seconds per bf16 step, a loaded one longer
CHECK_SECONDS = 600.0
STARTUP_SECONDS = 120.0  # at least this long for the child to import torch and compute the reference gradient


@dataclass
class Choice:
    precision: str  # fp32 | bf16
    channels_last: bool
    why: str
    seconds: dict[str, float]  # per probed path ("fp32", "bf16-nhwc", "matmul_bf16", ...): seconds per step or call
    broken: dict[str, str] = field(default_factory=dict)  # path -> why it is never used here (``check_paths``)

    def tags(self) -> dict[str, str]:
        tags = {"precision.chosen": self.precision, "channels_last.chosen": str(self.channels_last).lower(),
                "precision.why": self.why,
                "precision.probe": ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in sorted(self.seconds.items()))}
        if self.broken:
            tags["precision.broken"] = "; ".join(f"{k}: {v}" for k, v in sorted(self.broken.items()))
        return tags


def cpu_name() -> str:
    """The processor's model name (/proc/cpuinfo), else what ``platform`` knows: printed beside every timing."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_flags() -> set[str]:
    """The processor's instruction-set flags (/proc/cpuinfo), empty where unknown: which bf16 hardware it has."""
    try:
        line = next(l for l in Path("/proc/cpuinfo").read_text().splitlines() if l.startswith("flags"))
    except (OSError, StopIteration):
        return set()
    return set(line.split(":", 1)[1].split())


def machine(device: torch.device) -> str:
    """What a probe's answer holds for: the processor, its core count and torch's version."""
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
    return f"{name} · {os.cpu_count()} cores · {torch.get_num_threads()} threads · torch {torch.__version__}"


def best_seconds(fn, device: torch.device, reps: int = 3, slow: float = 0.5) -> float:
    """The fastest of ``reps`` calls of ``fn`` after one warm-up (kernel selection, allocation); one call only when
    the warm-up took ``slow`` seconds or more (a long call varies little, and the probe must stay short on a slow
    CPU: without AMX a pure fp32 step is ~1 s)."""
    def timed() -> float:
        tic = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter() - tic

    warm = timed()
    if reps == 0:  # the warm-up's own time is the answer (a first call: it includes kernel selection)
        return warm
    return min(timed() for _ in range(1 if warm >= slow else reps))


@torch.no_grad()
def _kernels(device: torch.device, n: int = 1024) -> dict[str, float]:
    """Seconds of an n×n×n matmul in fp32 and bf16. A bf16 matmul 10× slower than fp32's is not repeated: without
    AMX it takes 1.5–2.5 s, and one call says enough. n = 1024, not smaller: on a 2-core AMX Xeon a 768³ bf16
    matmul was only 1.7–2.1× fp32's (under the gate, depending on load) where 1024³ gave 4.2–4.5×."""
    a = torch.rand(n, n, generator=torch.Generator().manual_seed(0)).to(device)  # the run's RNG untouched
    b = a.bfloat16()
    out = {"matmul_fp32": best_seconds(lambda: a @ a, device)}
    # the first call alone where it is ≥ 10× fp32's (no bf16 hardware: 100–350× here); a first call with AMX can be
    # slower than fp32's too (kernel creation), so below that bf16 is timed like fp32
    once = best_seconds(lambda: b @ b, device, reps=0)
    out["matmul_bf16"] = once if once > 10 * out["matmul_fp32"] else min(once, best_seconds(lambda: b @ b, device))
    return out


def probe_batch_size(phases) -> int:
    """The batch size the probe times: the one the schedule trains the most images at (each epoch sees every image
    once, so the most epochs; a tie goes to the larger). The quick schedule's first 5 epochs are at batch 4, its
    last 20 at batch 32, where Model 2 (on cached stems) was 5 % faster channels_last and 10 % slower at batch 4."""
    epochs: dict[int, int] = {}
    for p in phases:
        epochs[p.batch_size] = epochs.get(p.batch_size, 0) + p.end - p.start
    return max(epochs, key=lambda b: (epochs[b], b))


def path_name(precision: str, channels_last: bool) -> str:
    return precision + ("-nhwc" if channels_last else "")


def _path_step(model: torch.nn.Module, x: torch.Tensor, device: torch.device, path: str, cache_stems: bool):
    """(a copy of ``model`` in train mode, a function running one training step of ``path`` on ``x``, forward and
    backward, on that copy). The run's model, loss and RNG are untouched (a mean square stands in for the loss: a
    few elementwise operations on the 55x74 output either way); with ``cache_stems`` the step is the run's, on
    cached stem features (``_probe_input``)."""
    m = copy.deepcopy(model).to(device).train()
    forward = m.forward_from_stems if cache_stems else m
    if path.endswith("-nhwc"):
        m.to(memory_format=torch.channels_last)
        x = x.contiguous(memory_format=torch.channels_last)

    def step() -> None:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=path.startswith("bf16")):
            pred = forward(x)
        pred.float().square().mean().backward()

    return m, step


def _step_seconds(model: torch.nn.Module, x: torch.Tensor, device: torch.device, path: str, cache_stems: bool) -> float:
    """Seconds of one training step of ``path`` (``_path_step``)."""
    m, step = _path_step(model, x, device, path, cache_stems)

    def timed() -> None:
        step()
        m.zero_grad(set_to_none=True)

    return best_seconds(timed, device, reps=2)


def _gradient(model: torch.nn.Module, x: torch.Tensor, device: torch.device, path: str,
              cache_stems: bool) -> torch.Tensor:
    """All parameter gradients of one step of ``path`` (``_path_step``), flattened, in fp32."""
    m, step = _path_step(model, x, device, path, cache_stems)
    step()
    return torch.cat([p.grad.flatten().float() for p in m.parameters() if p.grad is not None])


def check_child() -> None:
    """The child of ``check_paths``: reads (model, x, device, paths, cache_stems, threads) pickled on stdin, prints
    one JSON line before each path ({"start": path}) and one after ({"path": path, "why": null or why})."""
    model, x, device, paths, cache_stems, threads = pickle.loads(sys.stdin.buffer.read())
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model, x = model.to(device), x.to(device)
    reference = _gradient(model, x, device, "fp32", cache_stems)
    for path in paths:
        print(json.dumps({"start": path}), flush=True)
        why = None
        for _ in range(2):  # a broken kernel is not always broken on the first call
            g = _gradient(model, x, device, path, cache_stems)
            if not torch.isfinite(g).all():
                why = "non-finite gradients"
                break
            cos = torch.nn.functional.cosine_similarity(g, reference, dim=0).item()
            if cos < AGREEMENT:
                why = f"gradients disagree with fp32's (cosine {cos:.3f} < {AGREEMENT})"
                break
        print(json.dumps({"path": path, "why": why}), flush=True)


def _answers(child: subprocess.Popen, timeout: float, startup: float) -> tuple[list[dict], bool]:
    """The JSON lines ``check_child`` prints, up to its exit; True as well when it hung: no line for ``timeout``
    seconds once a path started (``startup`` before: importing torch and the reference gradient)."""
    sel = selectors.DefaultSelector()
    sel.register(child.stdout, selectors.EVENT_READ)
    lines, buf = [], b""
    deadline = time.monotonic() + startup
    try:
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not sel.select(left):
                return lines, True
            chunk = os.read(child.stdout.fileno(), 65536)
            if not chunk:
                return lines, False
            buf += chunk
            *done, buf = buf.split(b"\n")
            for line in done:
                text = line.decode(errors="replace")
                msg = json.loads(text) if text.startswith("{") else {}
                if msg:
                    lines.append(msg)
                    deadline = time.monotonic() + timeout  # each path gets its own time
    finally:
        sel.close()


def check_paths(model: torch.nn.Module, x: torch.Tensor, device: torch.device, paths: list[str],
                cache_stems: bool, timeout: float = CHECK_SECONDS) -> dict[str, str]:
    """The paths among ``paths`` (``fp32-nhwc``, ``bf16``, ``bf16-nhwc``) whose gradients on ``x``'s first
    ``CHECKED_IMAGES`` are not finite, disagree with plain fp32's, crash the process, or hang it (no answer for
    ``timeout`` seconds), each with why. Run in a child process so that a kernel that segfaults or deadlocks costs the
    child, not the run; a child that dies or hangs is killed and reaped (never left behind, even when the run itself
    is stopped meanwhile) and a new one checks the paths it had not reached."""
    broken: dict[str, str] = {}
    todo = list(paths)
    while todo:
        payload = pickle.dumps((copy.deepcopy(model).cpu(), x[:CHECKED_IMAGES].cpu(), device, todo, cache_stems,
                                torch.get_num_threads()))
        with tempfile.TemporaryFile() as given, tempfile.TemporaryFile() as err:
            given.write(payload)  # from a file, not a pipe: a child that never reads cannot block the run
            given.seek(0)
            child = subprocess.Popen([sys.executable, "-c", "from depthbench.precision import check_child; "
                                      "check_child()"], stdin=given, stdout=subprocess.PIPE, stderr=err)
            try:
                answers, hung = _answers(child, timeout, max(timeout, STARTUP_SECONDS))
            finally:
                if child.poll() is None:
                    child.kill()
                child.wait()
                child.stdout.close()
            err.seek(0)
            tail = err.read().decode(errors="replace").strip().splitlines()[-1:] or [""]
        current, done = None, set()
        for msg in answers:
            if "start" in msg:
                current = msg["start"]
            elif "path" in msg:
                current = None
                done.add(msg["path"])
                if msg["why"]:
                    broken[msg["path"]] = msg["why"]
        todo = [p for p in todo if p not in done]
        if current is not None:  # the child died or hung inside this path's step
            broken[current] = (f"hung the process (no answer in {timeout:.0f} s; it was killed)" if hung else
                               f"crashed the process (exit code {child.returncode})")
            todo.remove(current)
        elif todo:  # it died or hung before reaching any path: nothing can be trusted
            why = (f"no answer in {max(timeout, STARTUP_SECONDS):.0f} s; it was killed" if hung else
                   f"exit code {child.returncode}: {tail[0]}")
            broken.update({p: f"the check's process failed ({why})" for p in todo})
            todo = []
    for path, why in broken.items():
        log.warning("precision probe: %s is not used on this machine: %s", path, why)
    return broken


@torch.no_grad()
def _probe_input(model: torch.nn.Module, rgb: torch.Tensor, device: torch.device, cache_stems: bool) -> torch.Tensor:
    """The probe batch as the timed step reads it: RGB in [0, 1], or the frozen stems' features, computed once for
    every path (on a copy: the run's model stays in train mode)."""
    x = rgb.to(device).float().div_(255)
    return copy.deepcopy(model).to(device).eval().forward_stems(x) if cache_stems else x


def time_step(model: torch.nn.Module, rgb: torch.Tensor, device: torch.device, path: str, cache_stems: bool) -> float:
    """Seconds of one training step of ``path`` on the uint8 batch ``rgb``, timed as the probe times it (the sweep's
    estimate on a machine nothing measured before)."""
    return _step_seconds(model, _probe_input(model, rgb, device, cache_stems), device, path, cache_stems)


def choose(model: torch.nn.Module, rgb: torch.Tensor, device: torch.device, cache_stems: bool, bf16_checked: bool,
           layouts: tuple[bool, ...] = (False, True)) -> Choice:
    """Times the candidate paths (see the module docstring) and ``decide``s; ``layouts`` are the memory layouts
    to consider (one when the config fixes it)."""
    seconds = _kernels(device)
    bf16 = seconds["matmul_fp32"] / seconds["matmul_bf16"] >= KERNEL_GATE
    x = _probe_input(model, rgb, device, cache_stems)
    small = x[:CHECKED_IMAGES]
    paths = [path_name(p, nhwc) for p in (("fp32", "bf16") if bf16 else ("fp32",)) for nhwc in layouts]
    broken = check_paths(model, x, device, [p for p in paths if p != "fp32"], cache_stems)
    for p in paths:
        if p not in broken:
            seconds[p] = _step_seconds(model, small, device, p, cache_stems)
    choice = decide(seconds, layouts, bf16_checked, broken)
    timed = [path_name(choice.precision, nhwc) for nhwc in layouts if path_name(choice.precision, nhwc) in seconds]
    if len(timed) < 2 or len(x) <= len(small):
        return choice
    # the precision's speed ratio holds across batch sizes (Model 1: bf16 1.49x fp32 at batch 4, 1.62x at 32), the
    # layout's does not (Model 2: NHWC 10 % slower at batch 4, 5 % faster at 32): it is timed at the batch trained
    # most, and only for the chosen precision (at batch 32 each step costs seconds)
    seconds.update({f"{p} batch {len(x)}": _step_seconds(model, x, device, p, cache_stems) for p in timed})
    nhwc = best_layout(seconds, choice.precision, layouts)
    return replace(choice, channels_last=nhwc, why=f"{choice.why}; {'channels_last' if nhwc else 'contiguous'} at "
                   f"batch {len(x)}")


def best_layout(seconds: dict[str, float], precision: str, layouts: tuple[bool, ...]) -> bool | None:
    """channels_last for ``precision`` among the ``layouts`` it was timed in (NHWC only where it is clearly faster),
    None when neither was (both broken)."""
    timed = [nhwc for nhwc in layouts if path_name(precision, nhwc) in seconds]
    if len(timed) < 2:
        return timed[0] if timed else None
    whole = [k for k in seconds if k.startswith(precision + " batch ")]  # ``choose``'s second timing, when it ran
    suffix = whole[0].removeprefix(precision) if whole else ""
    return seconds[precision + suffix] / seconds[precision + "-nhwc" + suffix] >= LAYOUT_GAIN


def decide(seconds: dict[str, float], layouts: tuple[bool, ...], bf16_checked: bool,
           broken: dict[str, str] | None = None) -> Choice:
    """The choice from the probe's timings: ``matmul_fp32``/``matmul_bf16`` per call, and per step ``fp32``,
    ``fp32-nhwc``, ``bf16``, ``bf16-nhwc`` (the ones timed: a ``broken`` path is not)."""
    broken = dict(broken or {})

    def choice(p: str, why: str) -> Choice:
        return Choice(p, best_layout(seconds, p, layouts), why, seconds, broken)

    kernel_gain = seconds["matmul_fp32"] / seconds["matmul_bf16"]
    if kernel_gain < KERNEL_GATE:
        return choice("fp32",
                      f"a bf16 matmul is {kernel_gain:.2f}x an fp32 one's speed here (under {KERNEL_GATE}x): fp32")
    bf16_layout = best_layout(seconds, "bf16", layouts)
    if bf16_layout is None:
        return choice("fp32", "no bf16 path computes this model's gradients correctly here: fp32")
    gain = seconds[path_name("fp32", best_layout(seconds, "fp32", layouts))] / seconds[path_name("bf16", bf16_layout)]
    if gain < CLEARLY_FASTER:
        return choice("fp32", f"a bf16 step is {gain:.2f}x fp32's speed (under {CLEARLY_FASTER}x): fp32")
    if not bf16_checked:
        return choice("fp32", f"a bf16 step is {gain:.2f}x fp32's speed, but this model's bf16 check "
                      f"has not passed (model.bf16_checked=false): fp32")
    return choice("bf16", f"a bf16 step is {gain:.2f}x fp32's speed: bf16")


def _refuse_broken(broken: dict[str, str], precision: str, channels_last: bool | None) -> None:
    """A DepthbenchError when the configured precision (and layout) computes wrong gradients on this machine."""
    paths = [path_name(precision, nhwc) for nhwc in ((False, True) if channels_last is None else (channels_last,))]
    if all(p in broken for p in paths):
        raise DepthbenchError(
            f"trainer.precision={precision}"
            + ("" if channels_last is None else f" with model.channels_last={str(channels_last).lower()}")
            + " computes this model's gradients wrongly on this machine "
              f"({'; '.join(f'{p}: {broken[p]}' for p in paths)}): "
            f"training would diverge or crash. Use trainer.precision=auto (it measures which paths work) or "
            f"trainer.precision=fp32" + ("" if channels_last is None else ", or model.channels_last=null") + ".")


def slowdown(seconds: dict[str, float]) -> str | None:
    """A warning for ``trainer.precision=bf16`` where the kernels say bf16 is clearly slower, else None."""
    ratio = seconds["matmul_bf16"] / seconds["matmul_fp32"]
    if ratio < SLOWDOWN_WARNING:
        return None
    return (f"trainer.precision=bf16, but a bf16 matmul takes {ratio:.0f}x as long as an fp32 one on this machine: "
            f"training will be slower too. trainer.precision=auto measures both and picks the faster.")


def resolve(trainer, model_cfg, device: torch.device, model: torch.nn.Module, rgb: torch.Tensor) -> Choice:
    """The ``Choice`` a run trains with: ``trainer.precision`` and ``model.channels_last`` (the typed ``trainer`` and
    ``model`` groups), ``auto`` and null replaced by the probe's answer. The probe's answer is cached per machine,
    model and input, under ``trainer.cache_dir``. An explicit ``bf16`` costs only the kernel probe, and is warned about
    where bf16 matmuls are slower than fp32's; an explicit fp32 with an explicit layout costs nothing."""
    requested, layout = trainer.precision, model_cfg.channels_last
    cache_stems = trainer.cache_features and has_frozen_stems(model)
    if requested != "auto" and layout is not None:
        seconds, broken = ({}, {})
        if requested == "bf16":  # a bf16 kernel may be wrong here: checked before the run trusts it
            seconds = _kernels(device)
            if warning := slowdown(seconds):
                log.warning("%s (%s)", warning, machine(device))
            x = _probe_input(model, rgb, device, cache_stems)
            broken = check_paths(model, x, device, [path_name("bf16", layout)], cache_stems)
            _refuse_broken(broken, "bf16", layout)
        return Choice(requested, layout, "set in the config", seconds, broken)
    layouts = (False, True) if layout is None else (layout,)
    bf16_checked = model_cfg.bf16_checked
    key = {"machine": machine(device), "model": asdict(model_cfg), "input": list(rgb.shape), "cache_stems": cache_stems,
           # 2: the 1024³ gate, 3: check_paths, 4: layout at the batch
           "layouts": layouts, "bf16_checked": bf16_checked, "version": 4}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
    path = Path(os.path.expanduser(trainer.cache_dir)) / "probes" / f"{digest}.json"
    choice = None
    if path.exists():
        try:
            choice = Choice(**json.loads(path.read_text())["choice"])
        except (OSError, ValueError, TypeError, KeyError):
            log.warning("ignoring an unreadable probe cache %s", path)
    if choice is None:
        tic = time.perf_counter()
        choice = choose(model, rgb, device, cache_stems, bf16_checked, layouts)
        log.info("precision probe (%.1f s, cached in %s): %s", time.perf_counter() - tic, path, choice.why)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps({"key": key, "choice": asdict(choice)}, indent=1).encode()
        # parallel jobs probing at once: the last complete answer wins, none is half-read
        atomic_write(path, lambda f: f.write(text), "point trainer.cache_dir at a disk with room")
    precision = choice.precision if requested == "auto" else requested
    # an explicit precision takes its own best layout (bf16's NHWC may be broken where fp32's is fine); untimed
    # (bf16 without bf16 hardware): fp32's
    channels_last = choice.channels_last if requested == "auto" else best_layout(choice.seconds, precision, layouts)
    if channels_last is None:
        _refuse_broken(choice.broken, precision, layouts[0] if len(layouts) == 1 else None)
        channels_last = bool(choice.channels_last)
    if trainer.compile and precision == "bf16" and "bf16-nhwc" in choice.broken:
        # inductor lays convolutions out channels_last by itself, whatever the eager layout: a broken bf16 NHWC kernel
        # breaks the compiled bf16 path too (NaN at step 2 on the EPYC with AVX-512 bf16)
        if requested == "bf16":
            _refuse_broken({"bf16": "trainer.compile runs it channels_last, " + choice.broken["bf16-nhwc"]}, "bf16",
                           False)
        precision, channels_last = "fp32", bool(best_layout(choice.seconds, "fp32", layouts))
        choice = replace(choice, precision="fp32", channels_last=channels_last,
                         why=choice.why + "; compiled, bf16 runs channels_last, which is broken here: fp32")
    if requested != "auto":  # the probe chose the layout only: the tags say what the run trains with
        if requested == "bf16" and (warning := slowdown(choice.seconds)):
            log.warning("%s (%s)", warning, machine(device))
        choice = replace(choice,
                         why=f"precision {precision} set in the config; the probe alone would pick: {choice.why}")
    return replace(choice, precision=precision, channels_last=channels_last)
