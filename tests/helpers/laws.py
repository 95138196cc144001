"""Calling the laws from a test: plain floats and tuples in, numpy arrays out, in either execution mode.

A law called from Python takes floats and vectors as tuples of floats (``quadfleet.components.kernel``).
What comes back is a tuple of floats when the laws are compiled, a numpy array of shape ``(k,)`` or
``(k, 1)`` (or a 0-d array for a value) on the numpy path: :func:`arr` and :func:`num` turn either into
one form. A law that takes arrays and an element index is called with :func:`element` (the index its
element loop would give it: ``j`` compiled, ``slice(j, j + 1)`` on the numpy path, whose vectors are
``(3, n)`` columns), and the vectors it takes beside them with :func:`as_vector` (``vec.vector``: a
tuple compiled, a (3, 1) column on the numpy path). The rotation matrix of the tests is built from the
law ``rotate`` itself, column by column, so that identities of matrices check the laws and nothing else.
"""

from __future__ import annotations

import math

import numpy as np

from quadfleet.components.kernel import rows
from quadfleet.components.quaternion import rotate, rotate_back
from quadfleet.components.vec import vector

BASIS = tuple(tuple(float(x) for x in row) for row in np.eye(3))


def arr(v) -> np.ndarray:
    """A law's vector (a tuple of floats, or a (k,) / (k, 1) array) as a flat float array."""
    return np.asarray(v, dtype=float).reshape(-1)


def num(x) -> float:
    """A law's value (a float, or a 0-d / one-element array) as a float."""
    return float(np.asarray(x, dtype=float).reshape(-1)[0])


def tup(a) -> tuple[float, ...]:
    """An array (or sequence) as the tuple of floats a law takes for a vector."""
    return tuple(float(x) for x in np.asarray(a, dtype=float).reshape(-1))


def element(j: int):
    """Element ``j`` as ``for j in rows(...)`` names it in a law: ``j`` compiled, ``slice(j, j + 1)`` on the
    numpy path (an int there would make ``vec3(a, j)`` a (3,) vector next to (3, 1) constants)."""
    (index,) = rows(j, j + 1)
    return index


def as_vector(a):
    """A 3-vector in the form a law's element loop holds one (``vec.vector`` of its floats)."""
    return vector(*tup(a))


def matrix_of(f, Q) -> np.ndarray:
    """The 3x3 matrix of the linear map ``v -> f(Q, v)``: column k is ``f(Q, e_k)``."""
    Q = tup(Q)
    return np.column_stack([arr(f(Q, e)) for e in BASIS])


def rotation_matrix(Q) -> np.ndarray:
    """R(Q) (inertial -> body) from the law ``rotate``."""
    return matrix_of(rotate, Q)


def rotation_back_matrix(Q) -> np.ndarray:
    """The matrix of the law ``rotate_back``."""
    return matrix_of(rotate_back, Q)


def unit_quaternions(n: int, seed: int) -> np.ndarray:
    """``n`` random unit quaternions (rows), uniformly distributed on the sphere."""
    Q = np.random.default_rng(seed).normal(size=(n, 4))
    return Q / np.linalg.norm(Q, axis=1, keepdims=True)


def axis_angle(axis, angle: float) -> np.ndarray:
    """Unit quaternion ``[sin(a/2) n, cos(a/2)]``: a rotation by ``a`` about the unit axis ``n``."""
    n = np.asarray(axis, dtype=float)
    n = n / np.linalg.norm(n)
    return np.concatenate([math.sin(angle / 2.0) * n, [math.cos(angle / 2.0)]])


def skew(a) -> np.ndarray:
    """S(a) with S(a) b = a x b, written out."""
    x, y, z = (float(c) for c in a)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def central_jacobian(f, x, step: float) -> np.ndarray:
    """d f / d x by central differences for ``f: (3,) -> (3,)``; entry [i, k] is d f_i / d x_k."""
    x = np.asarray(x, dtype=float)
    J = np.empty((3, 3))
    for k in range(3):
        dx = np.zeros(3)
        dx[k] = step
        J[:, k] = (np.asarray(f(x + dx)) - np.asarray(f(x - dx))) / (2.0 * step)
    return J
