"""The map field's B-spline feature grid in C: value, gradient and Hessian of g(x, y) per sample.

Written by hand (the grid lookup by cell index has no CasADi form): for each sample the 4 x 4
control points of its cell, weighted by the tensor products of the uniform cubic B-spline weights
and their derivatives, summed per channel. numpy does the same as one gather and a batched
(K, 6, 16) @ (K, 16, C) product (``field.encodings._FrozenGrid.encode``): 0.3 / 0.6 ms for 200
samples without / with derivatives, mostly per-operation overhead and the gather's copy; this loop
reads the control points in place. Compiled and cached by ``field.compiled``; callers fall back to
numpy where it is not available.
"""

from __future__ import annotations

import ctypes
import functools

import numpy as np

from field.compiled import enabled, library, source_key

_SOURCE = r"""
#include <math.h>

static void weights(double s, double *w, double *d1, double *d2) {
  double s2 = s * s, s3 = s2 * s, t = 1.0 - s;
  w[0] = t * t * t / 6; w[1] = (3 * s3 - 6 * s2 + 4) / 6;
  w[2] = (-3 * s3 + 3 * s2 + 3 * s + 1) / 6; w[3] = s3 / 6;
  d1[0] = -(t * t) / 2; d1[1] = (3 * s2 - 4 * s) / 2; d1[2] = (-3 * s2 + 2 * s + 1) / 2; d1[3] = s2 / 2;
  d2[0] = t; d2[1] = 3 * s - 2; d2[2] = 1 - 3 * s; d2[3] = s;
}

/* cell index in [0, n - 1], local coordinate in [0, 1], 1 inside the bounds (else 0: clamped) */
static long long cell(double coord, double lo, double h, long long n, double *s, double *inside) {
  double g = (coord - lo) / h;
  *inside = (g >= 0 && g <= (double)n) ? 1.0 : 0.0;
  if (g < 0) g = 0;
  if (g > (double)n) g = (double)n;
  double f = floor(g);
  if (f > (double)(n - 1)) f = (double)(n - 1);
  if (f < 0) f = 0;
  *s = g - f;
  return (long long)f;
}

/* x (n, 3) rows (x, y, theta); grid (nodes_x * ny, c) row-major, control point ix * ny + iy.
   order 0: out (n, c) = g. order 1: out (n, 6, c) = g, dg/dsx, dg/dsy, d2/dsx2, d2/dsxdsy,
   d2/dsy2 (derivatives in the local coordinates), inside (n, 2). */
int grid_encode(const double *x, long long n, const double *grid, long long ny, long long c,
                double x0, double y0, double h, long long cx, long long cy, int order,
                double *out, double *inside) {
  double wx[4], dx[4], ddx[4], wy[4], dy[4], ddy[4];
  for (long long k = 0; k < n; ++k) {
    double sx, sy, inx, iny;
    long long ix = cell(x[3 * k], x0, h, cx, &sx, &inx);
    long long iy = cell(x[3 * k + 1], y0, h, cy, &sy, &iny);
    weights(sx, wx, dx, ddx);
    weights(sy, wy, dy, ddy);
    if (order == 0) {
      double *g = out + k * c;
      for (long long j = 0; j < c; ++j) g[j] = 0;
      for (int a = 0; a < 4; ++a)
        for (int b = 0; b < 4; ++b) {
          const double *p = grid + ((ix + a) * ny + (iy + b)) * c;
          double wgt = wx[a] * wy[b];
          for (long long j = 0; j < c; ++j) g[j] += wgt * p[j];
        }
      continue;
    }
    double *o = out + k * 6 * c;
    for (long long j = 0; j < 6 * c; ++j) o[j] = 0;
    for (int a = 0; a < 4; ++a)
      for (int b = 0; b < 4; ++b) {
        const double *p = grid + ((ix + a) * ny + (iy + b)) * c;
        double w0 = wx[a] * wy[b], w1 = dx[a] * wy[b], w2 = wx[a] * dy[b];
        double w3 = ddx[a] * wy[b], w4 = dx[a] * dy[b], w5 = wx[a] * ddy[b];
        for (long long j = 0; j < c; ++j) {
          double v = p[j];
          o[j] += w0 * v; o[c + j] += w1 * v; o[2 * c + j] += w2 * v;
          o[3 * c + j] += w3 * v; o[4 * c + j] += w4 * v; o[5 * c + j] += w5 * v;
        }
      }
    inside[2 * k] = inx;
    inside[2 * k + 1] = iny;
  }
  return 0;
}
"""

@functools.cache
def _loaded():
    """(library, its ``grid_encode``) or (None, None); built once a process (the library held here)."""
    lib = library("grid_encode", lambda: _SOURCE, source_key(_SOURCE))
    if lib is None:
        return None, None
    fn = lib.grid_encode
    fn.restype = ctypes.c_int
    return lib, fn


def _function():
    return _loaded()[1]


def available() -> bool:
    """Is the compiled kernel usable now (compiled code allowed, ``field.compiled.enabled``)?"""
    return enabled() and _function() is not None


def grid_encode(
    x: np.ndarray, grid: np.ndarray, ny: int, x0: float, y0: float, h: float, cells: tuple[int, int],
    order: int,
) -> tuple[np.ndarray, np.ndarray | None]:
    """B-spline features of (n, >= 2) samples on ``grid`` (control points (nx * ny, C), C-contiguous).

    order 0: (g (n, C), None). order 1: (out (n, 6, C): g and its first and second derivatives with
    respect to the cell-local coordinates (sx, sy) in the order g, gx, gy, gxx, gxy, gyy; inside
    (n, 2): 1 where x resp. y is within the bounds, 0 where clamped). RuntimeError if unavailable.
    """
    fn = _function()
    if fn is None:
        raise RuntimeError("the compiled grid kernel is not available")
    xs = np.ascontiguousarray(x[:, :3], dtype=np.float64)
    n, c = xs.shape[0], grid.shape[1]
    out = np.empty((n, c) if order == 0 else (n, 6, c))
    inside = np.empty((n, 2)) if order else None
    ptr = ctypes.POINTER(ctypes.c_double)
    dbl, ll = ctypes.c_double, ctypes.c_longlong
    fn(
        xs.ctypes.data_as(ptr), ll(n), grid.ctypes.data_as(ptr), ll(ny), ll(c), dbl(x0), dbl(y0), dbl(h),
        ll(cells[0]), ll(cells[1]), ctypes.c_int(order), out.ctypes.data_as(ptr),
        inside.ctypes.data_as(ptr) if inside is not None else None,
    )
    return out, inside


__all__ = ["available", "grid_encode"]
