"""Build the optional C kernels (hot loops of AAMED and of the simulator's renderers).

Every kernel is a plain shared library loaded with ctypes by ``sewerdrone.native``; each has a pure
NumPy/OpenCV fallback, so an install without a C compiler still works (slower, with a warning).
"""
from setuptools import Extension, setup

_FLAGS = ["-O3", "-std=c99", "-fno-strict-aliasing", "-Wall", "-Wno-unused-function"]

setup(
    ext_modules=[
        Extension("onboard.detection._aamed_c", ["onboard/detection/native/aamed.c"],
                  extra_compile_args=_FLAGS, optional=True),
        # the renderers: without Python's -fwrapv (its loops' index arithmetic then optimises, ~15 % faster ray
        # casting; no integer in them overflows, and floating point is untouched: the same images)
        Extension("sim._render_c", ["sim/native/render.c"], extra_compile_args=_FLAGS + ["-fno-wrapv"], optional=True),
        # the manhole filter's darkness test (its pixels are NumPy's bit for bit)
        Extension("onboard.detection._manhole_c", ["onboard/detection/native/manhole.c"],
                  extra_compile_args=_FLAGS + ["-ffp-contract=off"], optional=True),
        # the shaft fit: no contraction into FMA beyond the fma() it writes (its points are NumPy's bit for
        # bit); no errno and no FP traps, so that its loops vectorise (the values are the same)
        Extension("onboard.descent._shaft_c", ["onboard/descent/native/shaft.c"],
                  extra_compile_args=_FLAGS + ["-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math"],
                  optional=True),
        # the descent planner's per-pixel loops between OpenCV's calls (its masks are NumPy's bit for bit)
        Extension("onboard.descent._planner_c", ["onboard/descent/native/planner.c"],
                  extra_compile_args=_FLAGS + ["-ffp-contract=off"], optional=True),
    ]
)
