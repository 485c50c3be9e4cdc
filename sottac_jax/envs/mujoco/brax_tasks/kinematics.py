"""brax's math (``brax.math``) the tasks read their observations and rewards with, for numpy and jax.numpy."""

from __future__ import annotations


def rotate(xp, v, q):
    """``v [..., 3]`` rotated by the unit quaternion ``q [..., 4]`` (w, x, y, z), as ``brax.math.rotate``."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * xp.cross(u, v)
    return v + w * t + xp.cross(u, t)


def point_velocity(xp, cvel, subtree_com, rootid, point):
    """Linear velocity of ``point [..., n, 3]`` fixed to bodies whose ``cvel [..., n, 6]`` (MuJoCo's
    ``[angular, linear]`` at the subtree com of each body's root) is given; brax's ``xd``."""
    ang, vel = cvel[..., :3], cvel[..., 3:]
    return vel + xp.cross(ang, point - subtree_com[..., rootid, :]), ang


def safe_norm(xp, x):
    """``brax.math.safe_norm`` over the last axis: 0 where every entry is within 1e-8 of 0."""
    is_zero = xp.all(xp.abs(x) <= 1e-8, axis=-1, keepdims=True)
    return xp.linalg.norm(x + is_zero, axis=-1) * (1.0 - is_zero[..., 0])


def uniform_between(xp, u, low: float, high: float):
    """``jax.random.uniform``'s map of ``u ~ U[0, 1)`` onto ``[low, high)``."""
    return xp.maximum(low, u * (high - low) + low)


__all__ = ["point_velocity", "rotate", "safe_norm", "uniform_between"]
