"""Shared test fixtures: free ports and Zenoh link settings on loopback."""

from __future__ import annotations

import socket

import pytest

from sewerdrone.settings import LinkSettings


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port that was free a moment ago on 127.0.0.1."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def zenoh_settings() -> LinkSettings:
    """Peer-mode settings with a private rendezvous port, so tests never meet each other."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    return LinkSettings(drone_id="testdrone", listen=(ep,), connect=(ep,))


# -- CI tests what it claims (issue 13): under CI=true a test that would skip for want of Chromium, the
# C kernels or a module the install provides fails instead. Only the optional extras below may be
# skipped with importorskip (the install's extras, not needs of the demo).
import os as _os
import re as _re

OPTIONAL_EXTRAS = frozenset({"ray"})
_NEEDED = _re.compile(r"chromium|C kernel|kernel not built|not built|native|_render_c|_aamed_c", _re.IGNORECASE)
_IMPORT = _re.compile(r"could not import '([\w.]+)'")


def _ci() -> bool:
    return _os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def _needed_skip(reason: str) -> bool:
    m = _IMPORT.search(reason)
    if m:
        return m.group(1).split(".")[0] not in OPTIONAL_EXTRAS
    return bool(_NEEDED.search(reason))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    if not (_ci() and rep.skipped) or hasattr(rep, "wasxfail"):
        return
    reason = str(rep.longrepr[2]) if isinstance(rep.longrepr, tuple) and len(rep.longrepr) == 3 else str(rep.longrepr)
    if _needed_skip(reason):
        rep.outcome = "failed"
        rep.longrepr = f"CI=true: this test needs what the install provides and must not skip ({reason})"
