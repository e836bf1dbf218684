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
