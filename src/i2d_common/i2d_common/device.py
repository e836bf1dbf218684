"""Choosing the torch device from a parameter or flag: 'auto' picks CUDA when there is one.

torch is imported when the function runs, so ``i2d_common`` itself does not need it.
"""
from __future__ import annotations


def resolve_device(name: str | None, error: type[Exception] = ValueError):
    """'auto' (or empty) -> ``cuda`` if available else ``cpu``; 'cpu', 'cuda', 'cuda:N' as given.

    A name torch does not know, 'cuda' without a GPU, or another device type raises ``error``
    (the caller's set-up error class) with what was asked and what is possible.
    """
    import torch

    name = (name or 'auto').strip()
    if name == 'auto':
        return torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError) as exc:
        raise error(f"device {name!r} is not a torch device ('auto', 'cpu', 'cuda', 'cuda:N')") from exc
    if device.type == 'cuda' and not torch.cuda.is_available():
        raise error(f"device {name!r} asked for, but CUDA is not available (use 'auto' or 'cpu')")
    if device.type not in ('cpu', 'cuda'):
        raise error(f"device {name!r}: only 'cpu' and 'cuda' are supported")
    return device


def cpu_supports_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AMX or AVX512-BF16 in /proc/cpuinfo's flags).

    Without them torch emulates bf16 on the CPU, which is slower than float32."""
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith('flags'):
                    flags = set(line.split(':', 1)[1].split())
                    return bool(flags & {'amx_bf16', 'avx512_bf16'})
    except OSError:
        return False
    return False


def resolve_precision(name: str, device, error: type[Exception] = ValueError) -> str:
    """'auto' -> 'bf16' where ``device`` computes it natively (CUDA with bf16, or a CPU with
    :func:`cpu_supports_bf16`), else 'fp32'; 'fp32' and 'bf16' as given; anything else raises ``error``."""
    import torch

    name = (name or 'auto').strip()
    if name not in ('auto', 'fp32', 'bf16'):
        raise error(f"precision must be 'auto', 'fp32' or 'bf16', got {name!r}")
    if name != 'auto':
        return name
    if device.type == 'cuda':
        return 'bf16' if torch.cuda.is_bf16_supported() else 'fp32'
    return 'bf16' if cpu_supports_bf16() else 'fp32'


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), for benchmark reports; the platform's own
    description where that file is missing."""
    import platform

    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith('model name'):
                    return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or 'unknown CPU'
