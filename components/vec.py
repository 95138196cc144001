"""Small-vector algebra for the laws: 3-vectors and quaternions of one element (or of all elements).

The laws (``quadfleet.components.kernel``) never build a vector by hand; they use these functions, which
exist in the two forms of the two execution modes:

* compiled: a vector is a tuple of floats, ``vec3(a, j)`` is ``(a[j, 0], a[j, 1], a[j, 2])`` and every
  operation works component by component on registers;
* numpy: ``j`` is a slice over the elements, a vector is a ``(3, n)`` array (a component per row, an
  element per column, a view of the ``(n, 3)`` data where possible) and every operation is one numpy
  call for all elements. An element value (``a[j, c]``, ``dot3(a, b)``) is an ``(n,)`` array, which
  broadcasts against the ``(3, n)`` vectors as a per-element factor.

Either way ``v[0]``, ``v[1]``, ``v[2]`` are a vector's components. Quaternions ``[q1 q2 q3 eta]`` are
4-vectors in the same two forms (:func:`vec4`, :func:`quat`, :func:`vector_part`).
"""

from __future__ import annotations

import numpy as np

from quadfleet.components.kernel import COMPILED, inline_law

if COMPILED:

    @inline_law
    def vector(x, y, z):
        """The 3-vector (x, y, z) of element values."""
        return (x, y, z)

    @inline_law
    def vec3(a, j):
        """Row ``j`` of an (n, 3) array."""
        return (a[j, 0], a[j, 1], a[j, 2])

    @inline_law
    def vec3_at(a, j, c):
        """Entries ``c, c + 1, c + 2`` of row ``j`` of a 2-D array."""
        return (a[j, c], a[j, c + 1], a[j, c + 2])

    @inline_law
    def const3(a):
        """A (3,) array as a vector, the same for every element."""
        return (a[0], a[1], a[2])

    @inline_law
    def put3(a, j, v) -> None:
        """Write the 3-vector ``v`` into row ``j`` of an (n, 3) array."""
        a[j, 0] = v[0]
        a[j, 1] = v[1]
        a[j, 2] = v[2]

    @inline_law
    def put3_at(a, j, c, v) -> None:
        """Write the 3-vector ``v`` into entries ``c, c + 1, c + 2`` of row ``j``."""
        a[j, c] = v[0]
        a[j, c + 1] = v[1]
        a[j, c + 2] = v[2]

    @inline_law
    def vec4(a, j):
        """Row ``j`` of an (n, 4) array (a quaternion)."""
        return (a[j, 0], a[j, 1], a[j, 2], a[j, 3])

    @inline_law
    def vec4_at(a, j, c):
        """Entries ``c .. c + 3`` of row ``j`` of a 2-D array."""
        return (a[j, c], a[j, c + 1], a[j, c + 2], a[j, c + 3])

    @inline_law
    def put4(a, j, v) -> None:
        """Write the 4-vector ``v`` into row ``j`` of an (n, 4) array."""
        a[j, 0] = v[0]
        a[j, 1] = v[1]
        a[j, 2] = v[2]
        a[j, 3] = v[3]

    @inline_law
    def put4_at(a, j, c, v) -> None:
        """Write the 4-vector ``v`` into entries ``c .. c + 3`` of row ``j``."""
        a[j, c] = v[0]
        a[j, c + 1] = v[1]
        a[j, c + 2] = v[2]
        a[j, c + 3] = v[3]

    @inline_law
    def quat(v, s):
        """The quaternion ``[v; s]`` of a vector part and a scalar part."""
        return (v[0], v[1], v[2], s)

    @inline_law
    def vector_part(Q):
        """The vector part ``q`` of ``Q = [q; eta]``."""
        return (Q[0], Q[1], Q[2])

    @inline_law
    def add3(a, b):
        """a + b."""
        return (a[0] + b[0], a[1] + b[1], a[2] + b[2])

    @inline_law
    def sub3(a, b):
        """a - b."""
        return (a[0] - b[0], a[1] - b[1], a[2] - b[2])

    @inline_law
    def scale3(s, a):
        """s a for an element value ``s``."""
        return (s * a[0], s * a[1], s * a[2])

    @inline_law
    def scale4(s, a):
        """s a for a 4-vector."""
        return (s * a[0], s * a[1], s * a[2], s * a[3])

    @inline_law
    def add4(a, b):
        """a + b of 4-vectors."""
        return (a[0] + b[0], a[1] + b[1], a[2] + b[2], a[3] + b[3])

    @inline_law
    def sub4(a, b):
        """a - b of 4-vectors."""
        return (a[0] - b[0], a[1] - b[1], a[2] - b[2], a[3] - b[3])

    @inline_law
    def mul3(a, b):
        """The element-wise (Hadamard) product a (.) b."""
        return (a[0] * b[0], a[1] * b[1], a[2] * b[2])

    @inline_law
    def div3(a, b):
        """The element-wise quotient a / b."""
        return (a[0] / b[0], a[1] / b[1], a[2] / b[2])

    @inline_law
    def dot3(a, b):
        """a . b (summed in the order x, y, z)."""
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]

    @inline_law
    def dot4(a, b):
        """a . b of 4-vectors."""
        return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]

    @inline_law
    def cross3(a, b):
        """a x b."""
        return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])

    @inline_law
    def sign3(a):
        """sgn(a) component-wise (0 at 0)."""
        return (np.sign(a[0]), np.sign(a[1]), np.sign(a[2]))

    @inline_law
    def sig3(a, p):
        """``sig(a)^p = sgn(a) |a|^p`` component-wise (0 at 0)."""
        return (np.copysign(np.abs(a[0]) ** p, a[0]), np.copysign(np.abs(a[1]) ** p, a[1]),
                np.copysign(np.abs(a[2]) ** p, a[2]))  # fmt: skip

    @inline_law
    def map3(f, a, params):
        """``f(a_c, *params)`` for each component c: a law of one value applied to a vector.

        ``f`` returns a pair of values; the result is the pair of vectors."""
        x = f(a[0], *params)
        y = f(a[1], *params)
        z = f(a[2], *params)
        return (x[0], y[0], z[0]), (x[1], y[1], z[1])

else:
    _add_reduce = np.add.reduce
    # (a x b)_k = a_{k+1} b_{k+2} - a_{k+2} b_{k+1}: the six products in one take and one multiply
    _CROSS_A = np.array([1, 2, 0, 2, 0, 1])
    _CROSS_B = np.array([2, 0, 1, 1, 2, 0])

    def vector(x, y, z) -> np.ndarray:
        """The 3-vector (x, y, z) of element values, a (3, n) array ((3, 1) for plain numbers)."""
        shape = np.shape(x)
        if shape != np.shape(y) or shape != np.shape(z):  # (np.broadcast_shapes costs as much as the rest)
            shape = np.broadcast_shapes(shape, np.shape(y), np.shape(z))
        v = np.empty((3, *(shape or (1,))))
        v[0], v[1], v[2] = x, y, z
        return v

    def vec3(a: np.ndarray, j) -> np.ndarray:
        """Rows ``j`` of an (n, 3) array as a (3, n) view."""
        return a[j].T

    def vec3_at(a: np.ndarray, j, c: int) -> np.ndarray:
        """Entries ``c, c + 1, c + 2`` of rows ``j`` as a (3, n) view."""
        return a[j, c : c + 3].T

    def const3(a: np.ndarray) -> np.ndarray:
        """A (3,) array as a vector, the same for every element: (3, 1)."""
        return np.asarray(a)[:, None]

    def put3(a: np.ndarray, j, v) -> None:
        """Write the (3, n) vector ``v`` into rows ``j`` of an (n, 3) array."""
        a[j] = np.asarray(v).T

    def put3_at(a: np.ndarray, j, c: int, v) -> None:
        """Write the (3, n) vector ``v`` into entries ``c, c + 1, c + 2`` of rows ``j``."""
        a[j, c : c + 3] = np.asarray(v).T

    def vec4(a: np.ndarray, j) -> np.ndarray:
        """Rows ``j`` of an (n, 4) array as a (4, n) view."""
        return a[j].T

    def vec4_at(a: np.ndarray, j, c: int) -> np.ndarray:
        """Entries ``c .. c + 3`` of rows ``j`` as a (4, n) view."""
        return a[j, c : c + 4].T

    def put4(a: np.ndarray, j, v) -> None:
        """Write the (4, n) vector ``v`` into rows ``j`` of an (n, 4) array."""
        a[j] = np.asarray(v).T

    def put4_at(a: np.ndarray, j, c: int, v) -> None:
        """Write the (4, n) vector ``v`` into entries ``c .. c + 3`` of rows ``j``."""
        a[j, c : c + 4] = np.asarray(v).T

    def quat(v, s) -> np.ndarray:
        """The quaternion ``[v; s]``, (4, n)."""
        v = np.asarray(v)
        shape = v.shape[1:]
        if np.shape(s) not in ((), shape):
            shape = np.broadcast_shapes(shape, np.shape(s))
        Q = np.empty((4, *shape))
        Q[:3] = v
        Q[3] = s
        return Q

    def vector_part(Q: np.ndarray) -> np.ndarray:
        """The vector part ``q`` of ``Q = [q; eta]``, (3, n)."""
        return Q[:3]

    def add3(a, b) -> np.ndarray:
        """a + b."""
        return np.add(a, b)

    def sub3(a, b) -> np.ndarray:
        """a - b."""
        return np.subtract(a, b)

    def scale3(s, a) -> np.ndarray:
        """s a for an element value ``s``."""
        return np.multiply(s, a)

    scale4 = scale3
    add4 = add3
    sub4 = sub3

    def mul3(a, b) -> np.ndarray:
        """The element-wise (Hadamard) product a (.) b."""
        return np.multiply(a, b)

    def div3(a, b) -> np.ndarray:
        """The element-wise quotient a / b."""
        return np.divide(a, b)

    def dot3(a, b) -> np.ndarray:
        """a . b, an element value."""
        return _add_reduce(np.multiply(a, b), 0)

    dot4 = dot3

    def cross3(a, b) -> np.ndarray:
        """a x b."""
        p = np.asarray(a).take(_CROSS_A, 0) * np.asarray(b).take(_CROSS_B, 0)
        return p[:3] - p[3:]

    def sign3(a) -> np.ndarray:
        """sgn(a) component-wise (0 at 0)."""
        return np.sign(a)

    def sig3(a, p) -> np.ndarray:
        """``sig(a)^p = sgn(a) |a|^p`` component-wise (0 at 0)."""
        return np.copysign(np.abs(a) ** p, a)

    def map3(f, a, params):
        """``f(a_c, *params)`` for each component c, here on all components at once."""
        return f(np.asarray(a), *params)


@inline_law
def norm3(a):
    """|a|."""
    return np.sqrt(dot3(a, a))
