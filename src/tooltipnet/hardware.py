"""What the machine's CPU can do fast, for choosing the arithmetic of training and inference.

bfloat16 autocast pays only where the CPU has bf16 units (Intel AMX or AVX-512 BF16). Elsewhere oneDNN emulates
it, and a training step of the CPU preset took 15x as long as in float32 (AMD EPYC, AVX2: 749 against 51 ms a mask
at batch 32, 2026-12-18), while on the Xeon with AMX that the preset was tuned on it was 3-4x faster than float32
(docs/benchmarks.md, "A CPU without bf16 units"). ``train.precision: auto`` and the warnings of
``--precision bf16`` read this module, and inference checks here the device it is asked to run on.
"""

from __future__ import annotations

from functools import lru_cache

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
