"""What machine and which library versions produced a result.

Timings depend on the CPU (AMX makes bf16 matmuls ~6x fp32; without AVX512-BF16 bf16 is emulated
and slow) and physics depends on the MuJoCo version, so datasets and benchmark results record both.

    >>> import vertiplan.machine as vm
    >>> sorted(vm.cpu_info())  # doctest: +NORMALIZE_WHITESPACE
    ['cores', 'flags', 'model']
"""

from __future__ import annotations

import os
import platform
from importlib import metadata
from pathlib import Path

import torch

# The packages whose version changes results: physics (mujoco), ABI / bindings (ompl, torch,
# numpy) and the .rrd format (rerun-sdk). The drift check compares these with requirements.lock.
CRITICAL_PACKAGES = ("mujoco", "ompl", "torch", "numpy", "rerun-sdk")

# CPU features that decide which matmul kernels run (fp32 AVX-512, bf16 native or AMX tiles).
CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def cpu_info() -> dict[str, object]:
    """``{"model": str, "cores": int, "flags": {flag: bool}}`` for the flags in :data:`CPU_FLAGS`."""
    model, flags = platform.processor() or platform.machine(), set()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            key = key.strip()
            if key == "model name":
                model = value.strip()
            elif key in ("flags", "Features"):
                flags = set(value.split())
                break  # every core reports the same; the model name comes first
    return {"model": model, "cores": os.cpu_count() or 1, "flags": {f: f in flags for f in CPU_FLAGS}}


def native_bf16(info: dict[str, object] | None = None) -> bool:
    """True when the CPU computes bf16 natively (AVX512-BF16 or AMX-BF16). Elsewhere torch emulates
    bf16 on the CPU: slower than fp32, so neither the rollout nor training's ``amp=auto`` uses it."""
    flags = (info or cpu_info())["flags"]
    assert isinstance(flags, dict)
    return bool(flags.get("avx512_bf16") or flags.get("amx_bf16"))


def isa_tag(info: dict[str, object] | None = None) -> str:
    """The CPU features of :data:`CPU_FLAGS` this machine has, joined by ``+`` (e.g.
    ``"avx2+avx512f+avx512_bf16"``; ``"none"`` without any). Numpy's and torch's vector math take
    other code paths per feature set and differ in the last bits, and a closed-loop episode in rocks
    amplifies that: the same seed gives the same episode on machines of one tag, not across tags
    (episode records carry it)."""
    flags = (info or cpu_info())["flags"]
    assert isinstance(flags, dict)
    return "+".join(f for f in CPU_FLAGS if flags.get(f)) or "none"


def installed_version(package: str) -> str | None:
    """The installed distribution's version (``"4.0.1"``), or None when it is not installed."""
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def library_versions(packages: tuple[str, ...] = CRITICAL_PACKAGES) -> dict[str, str | None]:
    """Installed versions of ``packages`` (None for a missing one)."""
    return {p: installed_version(p) for p in packages}


def read_lock(path: str | Path) -> dict[str, str]:
    """``{name: version}`` from a pip-compile lock (``name==version`` lines; names normalised)."""
    pins = {}
    for line in Path(path).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" in line and not line.startswith("-"):
            name, _, version = line.partition("==")
            pins[_normalise(name)] = version.split(";", 1)[0].strip()
    return pins


def version_drift(lock: str | Path, packages: tuple[str, ...] = CRITICAL_PACKAGES) -> list[str]:
    """One line per package of ``packages`` whose installed version differs from ``lock``.

    Local version labels count only when the lock has one (``torch==2.13.0+cpu`` vs an installed
    ``2.13.0+cpu``): a lock entry ``2.13.0`` accepts ``2.13.0+cpu``."""
    pins, drift = read_lock(lock), []
    for p in packages:
        want, have = pins.get(_normalise(p)), installed_version(p)
        if want is None:
            drift.append(f"{p}: not in {Path(lock).name}")
        elif have is None:
            drift.append(f"{p}: not installed ({Path(lock).name} pins {want})")
        elif have != want and ("+" in want or have.split("+", 1)[0] != want):
            drift.append(
                f"{p}: installed {have}, {Path(lock).name} pins {want} "
                "(reinstall: rm .venv/.installed && make setup; or upgrade on purpose: make lock)"
            )
    return drift


def _normalise(name: str) -> str:
    return name.strip().lower().replace("_", "-").replace(".", "-")


def check_device(device: object) -> torch.device:
    """``device`` as a ``torch.device`` that exists on this machine, else ValueError saying why
    (an unknown device name, CUDA / MPS not available, a CUDA index beyond the devices present)."""
    try:
        dev = torch.device(device)  # type: ignore[arg-type]
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"unknown device {device!r}; use 'cpu', 'cuda', 'cuda:N' or 'mps'") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r}: CUDA is not available on this machine (use --device cpu)")
        n = torch.cuda.device_count()
        if dev.index is not None and dev.index >= n:
            raise ValueError(f"device {device!r}: this machine has {n} CUDA device(s)")
    elif dev.type == "mps":
        if not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
            raise ValueError(f"device {device!r}: MPS is not available on this machine (use --device cpu)")
    elif dev.type != "cpu":
        raise ValueError(f"device {device!r} is not supported; use 'cpu', 'cuda', 'cuda:N' or 'mps'")
    return dev
