"""Shading of the ray casters: the sky gradient, Blinn-Phong and the box-filtered checkerboard
ground (one source for both precisions, loaded through ``precision.kernel_module``)."""

import warp as wp

from frepd.precision import scalar_types

# Nothing here is differentiated: no adjoint code.
wp.set_module_options({"enable_backward": False})

T = scalar_types(__name__)
Real, Vec2, Vec3 = T.Real, T.Vec2, T.Vec3


@wp.func
def sky(d: Vec3) -> Vec3:
    """Sky colour (RGB in [0, 1]) along unit direction d: near-white straight down to blue straight up."""
    a = wp.clamp(Real(0.5) * (d[1] + Real(1.0)), Real(0.0), Real(1.0))
    return Vec3(Real(0.93), Real(0.95), Real(0.98)) * (Real(1.0) - a) + Vec3(Real(0.45), Real(0.62), Real(0.86)) * a


@wp.func
def blinn_phong(base: Vec3, n: Vec3, view: Vec3, light: Vec3, lit: Real) -> Vec3:
    """Blinn-Phong colour of ``base`` with unit normal n, seen along unit ``view`` (from the eye), lit from unit
    ``light`` (towards the light) with visibility ``lit`` (0 … 1)."""
    diffuse = wp.max(wp.dot(n, light), Real(0.0)) * lit
    h = wp.normalize(light - view)
    specular = wp.pow(wp.max(wp.dot(n, h), Real(0.0)), Real(48.0)) * lit * Real(0.35)
    return base * (Real(0.18) + Real(0.82) * diffuse) + Vec3(specular, specular, specular)


@wp.func
def triangle_wave(x: Real) -> Real:
    """∫₀ˣ of the square wave that is +1 on [2k, 2k+1) and -1 on [2k+1, 2k+2)."""
    return Real(1.0) - wp.abs(Real(2.0) * (Real(0.5) * x - wp.floor(Real(0.5) * x)) - Real(1.0))


@wp.func
def square_wave_mean(x: Real, w: Real) -> Real:
    """Mean of that square wave over [x - w/2, x + w/2] (x, w in cells): the box-filtered checker
    along one axis, ±1 for a point sample, tending to 0 as the footprint w grows."""
    if not (w <= Real(1.0e4)):
        return Real(0.0)  # a footprint of many cells (or none at the horizon): the mean
    if w < Real(1.0e-3):
        cell = wp.floor(x)
        return Real(1.0) - Real(4.0) * (Real(0.5) * cell - wp.floor(Real(0.5) * cell))
    return (triangle_wave(x + Real(0.5) * w) - triangle_wave(x - Real(0.5) * w)) / w


@wp.func
def ground_color(x: Vec3, footprint: Vec2, scale: Real) -> Vec3:
    """Checkerboard of cell size ``scale`` (m) at ground point x, averaged over a box of
    ``footprint`` (m along world x and z) so that it does not alias in the distance."""
    even = Real(0.5) + Real(0.5) * (square_wave_mean(x[0] / scale, footprint[0] / scale)
                                    * square_wave_mean(x[2] / scale, footprint[1] / scale))
    light = Vec3(Real(0.78), Real(0.78), Real(0.76))
    dark = Vec3(Real(0.66), Real(0.67), Real(0.66))
    return dark + (light - dark) * even
