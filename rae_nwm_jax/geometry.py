"""Planar poses and actions in SE(2) (docs/protocol.md#actions).

An action (or relative pose) is ``(dx, dy, dyaw)``: the translation expressed in the frame of the
pose it starts from, and the heading change in radians wrapped to ``[-pi, pi)``.

Units: these functions work on UN-normalized translations (metres, or waypoint spacings after
dividing by the dataset's ``metric_waypoint_spacing``); the model's min-max normalization lives in
``rae_nwm_jax.data.actions``. Every function here is equivariant to a uniform scale of the
translations (rotations do not change lengths), so composing already-normalized actions gives the
normalized composition whenever that normalization is a pure scale of ``(dx, dy)`` (as the
symmetric ``[-64, 64] -> [-1, 1]`` min-max map is).

The functions accept NumPy or JAX arrays and return the same kind, so the data pipeline can use
them in NumPy and the rollout under ``jit``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def array_module(*arrays):
    """jax.numpy when any input is a JAX array (or tracer), else numpy: the functions here (and
    ``data.actions``) answer in the kind of array they are given."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def wrap_angle(angle):
    """Wrap radians to ``[-pi, pi)``."""
    xp = array_module(angle)
    return xp.mod(angle + np.pi, 2 * np.pi) - np.pi


def rotate(xy, yaw):
    """Rotate vectors ``xy [..., 2]`` counter-clockwise by ``yaw [...]`` radians."""
    xp = array_module(xy, yaw)
    c, s = xp.cos(yaw), xp.sin(yaw)
    return xp.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def relative_pose(pos_from, yaw_from, pos_to, yaw_to):
    """The action taking pose ``from`` to pose ``to`` (docs/protocol.md#actions).

    ``dxy = (p_to - p_from) @ R(yaw_from)`` with ``R = [[c, -s], [s, c]]`` (i.e. rotate by
    ``-yaw_from``), ``dyaw = wrap(yaw_to - yaw_from)``.

    Args: positions ``[..., 2]``, yaws ``[...]`` in radians, in the same world frame.
    Returns: ``[..., 3]`` = ``(dx, dy, dyaw)``.
    """
    xp = array_module(pos_from, yaw_from, pos_to, yaw_to)
    dxy = rotate(xp.asarray(pos_to) - pos_from, -xp.asarray(yaw_from))
    return xp.concatenate([dxy, wrap_angle(xp.asarray(yaw_to) - yaw_from)[..., None]], axis=-1)


def step_actions(positions, yaws):
    """Per-step actions along a trajectory: step i goes from pose i to pose i+1, in pose i's frame.

    Args: ``positions [..., T, 2]``, ``yaws [..., T]``.
    Returns: ``[..., T-1, 3]``; ``compose_steps`` of steps i..j-1 equals ``relative_pose(i, j)``.
    """
    return relative_pose(positions[..., :-1, :], yaws[..., :-1], positions[..., 1:, :], yaws[..., 1:])


def compose(a, b):
    """SE(2) composition ``a ∘ b``: first ``a``, then ``b`` expressed in the frame ``a`` ends in.

    Args: ``a, b [..., 3]`` actions. Returns ``[..., 3]``.
    """
    xp = array_module(a, b)
    xy = a[..., :2] + rotate(b[..., :2], a[..., 2])
    return xp.concatenate([xy, wrap_angle(a[..., 2] + b[..., 2])[..., None]], axis=-1)


def accumulate_steps(steps):
    """Poses reached after each of ``k`` per-step actions, relative to the start pose.

    Args: ``steps [..., k, 3]`` (each in the previous step's frame).
    Returns: ``[..., k, 3]``; entry j is ``steps_0 ∘ ... ∘ steps_j``.
    """
    xp = array_module(steps)
    yaw_after = xp.cumsum(steps[..., 2], axis=-1)
    # Step j's translation is expressed in the heading reached after steps 0..j-1.
    heading_before = yaw_after - steps[..., 2]
    xy = xp.cumsum(rotate(steps[..., :2], heading_before), axis=-2)
    return xp.concatenate([xy, wrap_angle(yaw_after)[..., None]], axis=-1)


def compose_steps(steps):
    """Compose ``k`` per-step actions ``[..., k, 3]`` into the single direct action ``[..., 3]``."""
    if steps.shape[-1] != 3 or steps.ndim < 2:
        raise ValueError(f"compose_steps expects per-step actions [..., k, 3], got shape {steps.shape}")
    return accumulate_steps(steps)[..., -1, :]
