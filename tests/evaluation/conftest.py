"""The descent tests' forward model (a ToF camera looking into a known shaft) serves the harness tests too."""

from tests.onboard.descent.conftest import info, pose, render  # noqa: F401  (pytest fixtures)
