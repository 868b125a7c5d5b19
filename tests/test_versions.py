"""The installed physics- and ABI-critical packages are the ones requirements.lock pins.

A different MuJoCo changes contact physics (three physical tests failed on 4.1.0 for a simulator
validated on 4.0.1); this test fails first, with one line naming the package and both versions.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from vertiplan.machine import (
    CPU_FLAGS,
    CRITICAL_PACKAGES,
    cpu_info,
    installed_version,
    isa_tag,
    read_lock,
    version_drift,
)

LOCK = Path(__file__).resolve().parents[1] / "requirements.lock"


def test_installed_critical_packages_match_the_lock() -> None:
    drift = version_drift(LOCK)
    if drift:
        pytest.fail("installed versions drifted from requirements.lock: " + "; ".join(drift), pytrace=False)


def test_lock_pins_every_critical_package_exactly() -> None:
    pins = read_lock(LOCK)
    for p in CRITICAL_PACKAGES:
        assert p in pins, f"{p} missing from {LOCK.name}"
    assert pins["torch"].startswith("2.13.0"), pins["torch"]  # the CPU build on disk


def test_drift_names_the_package_and_both_versions(tmp_path: Path) -> None:
    lock = tmp_path / "requirements.lock"
    text = LOCK.read_text().replace(f"mujoco=={read_lock(LOCK)['mujoco']}", "mujoco==3.1.0")
    lock.write_text(text)
    (line,) = version_drift(lock)
    assert line.startswith("mujoco: installed ") and "pins 3.1.0" in line, line
    assert f"installed {installed_version('mujoco')}," in line


def test_cpu_info_reports_model_cores_and_flags() -> None:
    info = cpu_info()
    assert isinstance(info["model"], str) and info["model"]
    assert info["cores"] >= 1
    assert set(info["flags"]) >= {"avx512f", "avx512_bf16", "amx_bf16"}


def test_isa_tag_names_the_present_features_in_a_fixed_order() -> None:
    def info(*present: str) -> dict[str, object]:
        return {"flags": {f: f in present for f in CPU_FLAGS}}

    assert isa_tag(info("avx512_bf16", "avx2", "avx512f")) == "avx2+avx512f+avx512_bf16"
    assert isa_tag(info("avx2")) == "avx2"
    assert isa_tag(info()) == "none"
    assert isa_tag() == isa_tag(cpu_info())  # this machine's
