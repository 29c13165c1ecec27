"""The optional C kernels: found when built, refused with a reason when disabled, stale or missing."""
from __future__ import annotations

import pytest

from sewerdrone import native


@pytest.fixture(autouse=True)
def _fresh_cache(monkeypatch):
    monkeypatch.setattr(native, "_cache", {})
    monkeypatch.setattr(native, "_why", {})


@pytest.mark.parametrize("module", ["sim._render_c", "onboard.detection._aamed_c"])
def test_built_kernels_load_with_the_right_abi(module):
    lib = native.load(module)
    if lib is None:  # an install without a compiler: the reason must say so
        assert "not built" in native.why_missing(module)
        pytest.skip(native.why_missing(module))
    assert lib.sd_abi_version() == native.ABI_VERSION
    assert native.why_missing(module) == ""
    assert native.load(module) is lib  # loaded once


def test_disabled_by_the_environment(monkeypatch):
    monkeypatch.setenv("SEWERDRONE_NO_NATIVE", "1")
    assert native.load("sim._render_c") is None
    assert "SEWERDRONE_NO_NATIVE" in native.why_missing("sim._render_c")


def test_a_missing_kernel_says_it_is_not_built():
    assert native.load("sim._no_such_kernel") is None
    assert "sim._no_such_kernel is not built" in native.why_missing("sim._no_such_kernel")


def test_a_stale_kernel_is_refused(monkeypatch):
    monkeypatch.setattr(native, "ABI_VERSION", native.ABI_VERSION + 100)
    lib = native.load("sim._render_c")
    if "not built" in native.why_missing("sim._render_c"):
        pytest.skip("kernel not built")
    assert lib is None
    assert "stale" in native.why_missing("sim._render_c")


def test_bound_declares_a_kernel_once_and_keeps_it(monkeypatch):
    import ctypes

    calls = []

    def signatures():
        calls.append(1)
        return {"sd_abi_version": ([], ctypes.c_int)}

    monkeypatch.setattr(native, "_bound", {})
    first = native.bound("sim._render_c", "the renderer", signatures)
    assert native.bound("sim._render_c", "the renderer", signatures) is first and calls == [1]
    if first is not None:
        assert first.sd_abi_version() == native.ABI_VERSION
    assert native.bound("sim._no_such_kernel", "nothing", signatures) is None
