"""What the machine's CPU can do fast, for choosing the arithmetic of training and inference.

bfloat16 autocast pays only where the CPU has bf16 units (Intel AMX or AVX-512 BF16). Elsewhere oneDNN emulates
it, and a training step of the CPU preset took 15x as long as in float32 (AMD EPYC, AVX2: 749 against 51 ms a mask
at batch 32, 2026-12-18), while on the Xeon with AMX that the preset was tuned on it was 3-4x faster than float32
(docs/benchmarks.md, "A CPU without bf16 units"). ``train.precision: auto`` and the warnings of
``--precision bf16`` read this module, and inference checks here the device it is asked to run on. A training run
and the long loops of prediction and evaluation also watch here for other processes on their cores
(:class:`ContentionWatch`), which can slow them far more than their share of the cores.
"""

from __future__ import annotations

import os
import sys
import time
from functools import lru_cache
from pathlib import Path

#: ``train.precision`` values besides Lightning's own: ``auto`` picks by :func:`auto_precision`.
AUTO_PRECISION = "auto"
#: Lightning precision strings that run bfloat16 arithmetic.
BF16_PRECISIONS = ("bf16-mixed", "bf16-true")


@lru_cache(maxsize=1)
def cpu_has_fast_bf16() -> bool:
    """True where the CPU has bf16 units that PyTorch uses (AMX tiles or AVX-512 BF16)."""
    import torch

    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    found = [getattr(torch.cpu, name) for name in probes if hasattr(torch.cpu, name)]
    if not found:  # a PyTorch without the probes: oneDNN's own view (true on any AVX-512 CPU)
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return any(bool(probe()) for probe in found)


def auto_precision(accelerator: str = "cpu") -> str:
    """The Lightning precision ``train.precision: auto`` trains in: ``bf16-mixed`` on a CPU with bf16 units or
    on a GPU that supports bf16, else ``32``."""
    import torch

    if accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available()):
        return "bf16-mixed" if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else "32"
    return "bf16-mixed" if cpu_has_fast_bf16() else "32"


def slow_bf16_warning(what: str) -> str | None:
    """A one-line warning for ``what`` run in bfloat16 on a CPU without bf16 units; None where it is fast."""
    if cpu_has_fast_bf16():
        return None
    return (f"{what}: this CPU has no bf16 units (AMX or AVX-512 BF16), so bfloat16 is emulated and slower than "
            f"float32 (15x for a training step of the CPU preset on an AVX2 CPU); use float32 ('32')")


#: Device types inference runs on; a GPU through the same torch build (CUDA, or Apple's MPS).
INFERENCE_DEVICE_TYPES = ("cpu", "cuda", "mps")


def check_device(device, name: str = "device"):
    """``device`` (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"`` or a ``torch.device``) as a ``torch.device`` that
    this machine has, else a one-line :class:`~tooltipnet.errors.InputError` naming ``name`` (the argument, or the
    command-line flag that set it). Checked before any weights move, so a wrong device leaves the model as it was."""
    import torch

    from tooltipnet.errors import InputError

    try:
        chosen = torch.device(device)
    except (RuntimeError, TypeError):
        raise InputError(f"{name} {device!r}: not a device; choose one of {', '.join(INFERENCE_DEVICE_TYPES)} "
                         "(a GPU by number: cuda:1)") from None
    if chosen.type not in INFERENCE_DEVICE_TYPES:
        raise InputError(f"{name} {device!r}: choose one of {', '.join(INFERENCE_DEVICE_TYPES)}")
    if chosen.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise InputError(f"{name} {device!r}: torch sees no CUDA GPU here (torch {torch.__version__}, "
                             f"CUDA build {torch.version.cuda or 'none'}); use cpu")
        if chosen.index is not None and chosen.index >= count:
            raise InputError(f"{name} {device!r}: torch sees {count} CUDA GPU{'s' if count > 1 else ''} "
                             f"(cuda:0{f'-cuda:{count - 1}' if count > 1 else ''})")
        if chosen.index is None:
            chosen = torch.device("cuda", torch.cuda.current_device())
    if chosen.type == "mps" and not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
        raise InputError(f"{name} {device!r}: this torch build or machine has no MPS device; use cpu")
    if chosen.type == "cpu":
        chosen = torch.device("cpu")  # "cpu:0" and "cpu" are one device
    return chosen


#: Other processes' CPU use, in cores, above which training beside them is warned about. Two torch processes of
#: two threads each on two cores nearly stopped a training run (60 steps in 12 minutes against about 60 a minute
#: alone, docs/bench-model.md "Session 28"): OpenMP threads that wait at a barrier for a thread the kernel has
#: preempted make the slowdown far worse than the share of cores lost.
CONTENTION_MARGIN_CORES = 0.5
#: Seconds between two looks at what else runs on the CPU, and at least between two warnings about it.
CONTENTION_CHECK_S = 60.0
CONTENTION_REPEAT_S = 600.0


def machine_cores() -> int:
    """The machine's CPU count, as ``/proc/stat``'s busy time counts them."""
    return os.cpu_count() or 1


def _tree_cpu_ticks(root: int) -> int:
    """Clock ticks of CPU spent by ``root`` and every process descended from it (a training run's data-loader
    workers are its children), each process's ``/proc/PID/stat`` read once: its parent and its utime, stime and
    the times of the children it has reaped."""
    parent_of: dict[int, int] = {}
    ticks_of: dict[int, int] = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            try:
                stat = Path(entry.path, "stat").read_text()
            except OSError:  # gone between the listing and the read
                continue
            fields = stat[stat.rindex(")") + 2:].split()
            pid = int(entry.name)
            parent_of[pid] = int(fields[1])
            ticks_of[pid] = sum(int(v) for v in fields[11:15])
    children: dict[int, list[int]] = {}
    for pid, parent in parent_of.items():
        children.setdefault(parent, []).append(pid)
    tree, todo = set(), [root]
    while todo:
        pid = todo.pop()
        if pid not in tree:
            tree.add(pid)
            todo += children.get(pid, [])
    return sum(ticks_of.get(pid, 0) for pid in tree)


class CpuShare:
    """CPU time, in cores, used by a process tree and by everything else on the machine between two calls of
    :meth:`sample`. Read from Linux's ``/proc`` (``available`` is False elsewhere, and ``sample`` returns None).

    ``root`` names the tree (this process by default). A child that ended between two samples stays the tree's
    once its parent has reaped it (the kernel adds its time to the parent's); until then it counts as the
    others'. A data-loader worker lives as long as its run, so this stays small against the seconds a check
    spans."""

    def __init__(self, root: int | None = None):
        self.root = os.getpid() if root is None else root
        self.available = Path("/proc/stat").is_file()
        self._tick = 1.0 / os.sysconf("SC_CLK_TCK") if self.available else 0.0
        self._last = self._read() if self.available else None

    def _read(self) -> tuple[float, float, float]:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
        jiffies = [int(v) for v in fields[:8]]  # user nice system idle iowait irq softirq steal
        busy = (sum(jiffies) - jiffies[3] - jiffies[4]) * self._tick
        own = _tree_cpu_ticks(self.root) * self._tick
        return time.monotonic(), busy, own

    def sample(self) -> tuple[float, float] | None:
        """``(own_cores, other_cores)`` on average since the last call (or since construction)."""
        if not self.available:
            return None
        now = self._read()
        (t0, busy0, own0), (t1, busy1, own1) = self._last, now
        self._last = now
        wall = max(t1 - t0, 1e-6)
        own = max(own1 - own0, 0.0) / wall
        return own, max((busy1 - busy0) / wall - own, 0.0)


def contention_warning(what: str, threads: int, other_cores: float, cores: int | None = None) -> str | None:
    """A one-line warning where ``what``, running ``threads`` threads, shares its cores with other processes that
    used ``other_cores`` cores; None where the machine has room for both."""
    if cores is None:
        cores = machine_cores()
    if other_cores < CONTENTION_MARGIN_CORES or threads + other_cores <= cores + CONTENTION_MARGIN_CORES:
        return None
    return (f"{what}: other processes are using {other_cores:.1f} of this machine's {cores} cores beside its "
            f"{threads} threads; torch threads that share cores can run many times slower (two 2-thread runs on 2 "
            f"cores: about 12x), so give each job its own cores (fewer threads: train.threads, --threads) or run "
            f"them one after another")


class ContentionWatch:
    """For a long job's loop: :meth:`check` looks at :class:`CpuShare` at most every ``every_s`` seconds
    (``CONTENTION_CHECK_S``) and returns :func:`contention_warning`'s line where others take the job's cores, at
    most every ``repeat_s`` seconds (``CONTENTION_REPEAT_S``); None otherwise (and always where ``/proc`` is
    missing). ``threads``: the job's compute threads (torch's, where torch is loaded, by default)."""

    def __init__(self, what: str, threads: int | None = None, every_s: float | None = None,
                 repeat_s: float | None = None, root: int | None = None):
        if threads is None:
            threads = sys.modules["torch"].get_num_threads() if "torch" in sys.modules else 1
        self.what, self.threads = what, int(threads)
        self.every_s = CONTENTION_CHECK_S if every_s is None else every_s
        self.repeat_s = CONTENTION_REPEAT_S if repeat_s is None else repeat_s
        self.share = CpuShare(root)
        self.own_cores = self.other_cores = None
        self._checked, self._warned = time.monotonic(), float("-inf")

    def check(self) -> str | None:
        now = time.monotonic()
        if not self.share.available or now - self._checked < self.every_s:
            return None
        self._checked = now
        self.own_cores, self.other_cores = self.share.sample()
        message = contention_warning(self.what, self.threads, self.other_cores)
        if message is None or now - self._warned < self.repeat_s:
            return None
        self._warned = now
        return message
