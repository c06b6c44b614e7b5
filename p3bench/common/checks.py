"""Checks of user input that every entry point shares, so that one rule holds everywhere and every check runs
before any work: seeds, counts, devices, and a writable ``$P3BENCH_HOME``.

Each raises :class:`~p3bench.errors.P3BenchError` with the offending value and the fix.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from p3bench.errors import P3BenchError


def check_seed(seed: int, option: str = "--seed") -> int:
    """A seed is a whole number >= 0 (numpy's ``SeedSequence`` takes no negative entropy)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise P3BenchError(f"{option} {seed} is not a seed.", f"use a whole number >= 0, e.g. {option} 0.")
    return seed


def check_bootstrap_gamma(estimator: str, gamma: float) -> None:
    """A value fitted by bootstrapping (FQE, LSTD-Q) needs ``0 < gamma < 1``: at gamma 1 an infinite-horizon
    value has no fixed point."""
    if not 0.0 < gamma < 1.0:
        raise P3BenchError(
            f"{estimator} needs 0 < gamma < 1, got gamma={gamma}: an infinite-horizon value has no fixed point "
            "at gamma 1.",
            "for the undiscounted return use the model-based estimator: model-heldout:gamma=1,horizon=1000.",
        )


def check_positive(value: float, option: str, whole: bool = True) -> float:
    """A count (``whole``) or an amount that must be above zero."""
    if whole and (isinstance(value, bool) or not isinstance(value, int)):
        raise P3BenchError(
            f"{option} {value} is not a whole number.", f"use a whole number >= 1 for {option}."
        )
    if not value > 0:
        raise P3BenchError(
            f"{option} {value} is not positive.", f"use {option} {'1 or more' if whole else 'above 0'}."
        )
    return value


def check_device(device: str) -> str:
    """A torch device this machine has: ``cpu``, or ``cuda`` / ``cuda:N`` / ``mps`` where torch can use it."""
    import torch

    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise P3BenchError(
            f"--device {device!r} is not a torch device ({error}).", "use cpu, cuda or cuda:N."
        ) from None
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            build = (
                "a CPU-only build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}, but no GPU"
            )
            raise P3BenchError(
                f"--device {device}: this torch ({torch.__version__}, {build}) cannot use CUDA.",
                "use --device cpu, or run on a machine with a GPU and a CUDA build of torch.",
            )
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise P3BenchError(
                f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s).",
                f"use cuda:0 to cuda:{torch.cuda.device_count() - 1}.",
            )
    elif parsed.type == "mps" and not torch.backends.mps.is_available():
        raise P3BenchError(f"--device {device}: MPS is not available here.", "use --device cpu.")
    elif parsed.type not in ("cpu", "cuda", "mps"):
        raise P3BenchError(f"--device {device}: p3bench runs on cpu, cuda or mps.", "use --device cpu.")
    return device


def has_fast_bfloat16(device: str) -> bool:
    """Whether bfloat16 matrix products beat float32 ones on ``device``: a CUDA GPU that supports bfloat16, or a
    CPU with AMX or AVX-512 BF16 units. Without them oneDNN emulates bfloat16 (measured on an AMD EPYC without
    either: a training step 14x slower than in float32)."""
    import torch

    parsed = torch.device(device)
    if parsed.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if parsed.type != "cpu":
        return False
    from p3bench.common.provenance import cpu_flags

    return bool({"amx_bf16", "avx512_bf16"} & cpu_flags())


def check_writable_home() -> Path:
    """Create ``$P3BENCH_HOME`` if needed and prove it writable (a file is written and removed), before work.

    :raises P3BenchError: when it is under a regular file, unwritable, or otherwise unusable.
    """
    from p3bench import paths

    home = paths.home()
    try:
        home.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=home, prefix=".write-check-"):
            pass
    except NotADirectoryError:
        blocker = next((parent for parent in [home, *home.parents] if parent.is_file()), home)
        raise P3BenchError(
            f"P3BENCH_HOME={home} cannot be a directory: {blocker} is a regular file.",
            "set P3BENCH_HOME to a directory path (export P3BENCH_HOME=~/p3bench).",
        ) from None
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise P3BenchError(
            f"P3BENCH_HOME={home} is not writable ({reason}).",
            "set P3BENCH_HOME to a directory you can write (export P3BENCH_HOME=~/p3bench)"
            + (", or fix its permissions" if isinstance(error, PermissionError) else "")
            + ".",
        ) from None
    if not os.access(home, os.W_OK | os.X_OK):
        raise P3BenchError(
            f"P3BENCH_HOME={home} is not writable.", "set P3BENCH_HOME to a directory you can write."
        )
    return home
