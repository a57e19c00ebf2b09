"""Serial-arm kinematics read from MJCF, and batched, differentiable inverse kinematics.

An :class:`Arm` is the kinematic chain from a named base body to a named site of any MJCF model
(hinge and slide joints). It is read off MuJoCo's *compiled* model, so every way MJCF can state a
frame (``pos``, ``quat``, ``euler``, ``axisangle``, ``xyaxes``, ``zaxis``, ``<frame>``, defaults,
``angle="degree"``) and a joint's ``pos`` and ``ref`` mean here exactly what they mean to MuJoCo.

Frames and units: ``T_base_ee`` (..., 4, 4) maps points in the end-effector (site) frame to the base
body's frame; joint values ``q`` (..., n) are radians (hinge) or metres (slide), ordered from the
base outwards. All arrays broadcast over leading batch dimensions.

Inverse kinematics is Levenberg-Marquardt on the 6-D pose error, written for one seed and one target
and batched with ``jax.vmap`` over seeds and targets. Failure is data (``IKResult.ok``), never NaN
and never an exception inside ``jit``.
"""

from __future__ import annotations

import dataclasses
import enum
import os
from typing import Any

import jax
import jax.numpy as jnp


class _LazyMujoco:
    """MuJoCo, imported on first use: only MJCF parsing needs it, so the kinematics itself (FK, IK)
    runs where MuJoCo is not installed."""

    def __getattr__(self, name: str):
        import mujoco as _mujoco

        return getattr(_mujoco, name)


mujoco = _LazyMujoco()
import numpy as np

from jaxreorient import _jax_setup
from jaxreorient._jax_setup import full_precision
from jaxreorient.geometry import ROTATION_ATOL, check_rigid, is_traced, log_so3, make_T

__all__ = ["Arm", "IKConfig", "IKResult", "IKStatus", "fk_frames", "fk_joint_frames", "ik_along_path",
           "ik_sensitivity"]

_HINGE, _SLIDE = 3, 2  # mujoco.mjtJoint.mjJNT_HINGE, mjJNT_SLIDE (checked in the tests)
# Seed range (per side) for joints without limits: a full turn for hinges, metres for slides.
_UNLIMITED_SLIDE_SEED = 1.0
# A target stops early once a seed's errors are below this fraction of the tolerances times the
# square root of the working precision's epsilon (1.5e-10 m in float64 at pos_tol = 1 mm): q then
# sits on the target to rounding, not just inside the tolerance (what the implicit gradient assumes).
_POLISH = 10.0
# Inside a program a target counts as rigid when its rotation block is within this of orthonormal
# (|R^T R - I| entries) and its last row within it of [0, 0, 0, 1]: ten times the host check's
# tolerance, so that targets composed from float32 products inside a program still pass.
_TRACED_RIGID_ATOL = 10 * ROTATION_ATOL


class IKStatus(enum.IntEnum):
    """Why :meth:`Arm.ik` succeeded or not for a target (``IKResult.status``, int32 inside programs)."""

    OK = 0
    """A seed meets both tolerances."""
    NOT_REACHED = 1
    """No seed meets both tolerances (out of reach, or the iterations ran out): ``q`` is the
    nearest miss and ``pos_err``/``rot_err`` its errors."""
    NON_FINITE_TARGET = 2
    """The target holds NaN or inf (only inside a program: outside, :meth:`Arm.ik` raises)."""
    NOT_RIGID_TARGET = 3
    """The target is not a rigid transform (rotation block not orthonormal with det +1, or last row
    not [0, 0, 0, 1]; only inside a program: outside, :meth:`Arm.ik` raises)."""


# --------------------------------------------------------------------------------------------
# Small dense algebra written with elementwise ops only (no dot/solve ops): inside the IK loop
# XLA then fuses a whole iteration into a few kernels, which is what makes it fast on a GPU.
# --------------------------------------------------------------------------------------------


def _mm(A: jax.Array, B: jax.Array) -> jax.Array:
    """(..., 3, 3) @ (..., 3, 3)."""
    return A[..., :, 0:1] * B[..., 0:1, :] + A[..., :, 1:2] * B[..., 1:2, :] + A[..., :, 2:3] * B[..., 2:3, :]


def _mv(A: jax.Array, v: jax.Array) -> jax.Array:
    """(..., 3, 3) @ (..., 3)."""
    return A[..., :, 0] * v[..., 0:1] + A[..., :, 1] * v[..., 1:2] + A[..., :, 2] * v[..., 2:3]


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    """(..., 3) x (..., 3)."""
    return jnp.stack(
        [a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
         a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
         a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]],
        axis=-1,
    )


def _spd_solve(A: jax.Array, b: jax.Array) -> jax.Array:
    """Solve ``A x = b`` for one symmetric positive-definite (n, n) ``A`` and (n,) ``b``.

    Cholesky unrolled over the static size n, so it is plain elementwise arithmetic.
    """
    n = b.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = A[j, j] - sum((L[j][k] * L[j][k] for k in range(j)), jnp.zeros_like(b[0]))
        L[j][j] = jnp.sqrt(jnp.maximum(d, jnp.finfo(b.dtype).tiny))
        for i in range(j + 1, n):
            L[i][j] = (A[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros_like(b[0]))) / L[j][j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum((L[i][k] * y[k] for k in range(i)), jnp.zeros_like(b[0]))) / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), jnp.zeros_like(b[0]))) / L[i][i]
    return jnp.stack(x)


# --------------------------------------------------------------------------------------------
# The arm
# --------------------------------------------------------------------------------------------


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Arm:
    """A serial chain of n hinge/slide joints from a base body to an end-effector site.

    The pose of the end effector is
    ``T_base_ee = T_prev_joint[0] M(q_0) T_prev_joint[1] M(q_1) ... M(q_{n-1}) T_joint_ee``
    where ``M(q_i)`` turns about (hinge) or slides along (slide) the z axis of joint i's frame:
    each joint's axis is folded into its frame, so the axis is ``T_prev_joint[i, :3, 2]`` in the
    previous moving frame. Build it with :meth:`from_mjcf`.

    Attributes:
      T_prev_joint: (n, 4, 4) fixed transform from joint i-1's moving frame (the base for i = 0)
        to joint i's frame (origin at the joint anchor, z along the joint axis, before the joint
        moves). MuJoCo's joint ``ref`` is folded in, so ``q`` here equals MuJoCo's ``qpos``.
      T_joint_ee: (4, 4) fixed transform from the last joint's moving frame to the site.
      is_slide: (n,) True for slide (prismatic) joints, False for hinges.
      q_limits: (n, 2) lower and upper joint limits, radians or metres; +-inf where unlimited.
      joint_names: the n MJCF joint names, base outwards (static).
      base_body: name of the base body (static).
      ee_site: name of the end-effector site (static).
      spheres: the links' collision spheres, or None.
    """

    T_prev_joint: jax.Array
    T_joint_ee: jax.Array
    is_slide: jax.Array
    q_limits: jax.Array
    joint_names: tuple[str, ...] = dataclasses.field(metadata={"static": True})
    base_body: str = dataclasses.field(metadata={"static": True})
    ee_site: str = dataclasses.field(metadata={"static": True})
    spheres: Any = None
    """Collision spheres attached to the joint frames (:class:`jaxreorient.planning.collision.ArmSpheres`,
    from the same MJCF: :func:`jaxreorient.planning.collision.with_spheres`), or None: the planner
    then checks no collisions of the links."""

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    # ---------------------------------------------------------------- construction

    @classmethod
    def from_mjcf(cls, xml_or_path: str | os.PathLike | mujoco.MjModel, base_body: str, ee_site: str) -> Arm:
        """Read the chain from ``base_body`` to the site ``ee_site`` of an MJCF model.

        Args:
          xml_or_path: MJCF text (a string starting with ``<``), a path to an MJCF file, or a
            compiled ``mujoco.MjModel``.
          base_body: name of the body whose frame is the base frame (``"world"`` allowed).
          ee_site: name of the end-effector site; the base body must be one of its ancestors.

        Raises:
          ValueError: the model does not compile, the body or site is missing, the base is not an
            ancestor of the site, a joint on the path is not a hinge or slide, or there is none.
        """
        model = _load_model(xml_or_path)
        site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, ee_site)
        if site_id < 0:
            names = [model.site(i).name for i in range(model.nsite)]
            raise ValueError(f"ee_site {ee_site!r} is not a site of the model (sites: {names})")
        base_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, base_body)
        if base_id < 0:
            names = [model.body(i).name for i in range(model.nbody)]
            raise ValueError(f"base_body {base_body!r} is not a body of the model (bodies: {names})")

        # Bodies strictly below the base down to the site's body, base outwards.
        path = []
        b = int(model.site_bodyid[site_id])
        while b != base_id:
            if b == 0:
                chain = [model.body(i).name for i in reversed(path)]
                raise ValueError(f"base_body {base_body!r} is not an ancestor of site {ee_site!r} "
                                 f"(the site's body chain from the world: {chain})")
            path.append(b)
            b = int(model.body_parentid[b])
        path.reverse()

        T_acc = np.eye(4)  # fixed transform accumulated since the last joint's moving frame
        T_prev_joint, slides, limits, names = [], [], [], []
        for b in path:
            T_acc = T_acc @ _T_from_pos_quat(model.body_pos[b], model.body_quat[b])
            for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
                jtype, jname = int(model.jnt_type[j]), model.joint(j).name
                if jtype not in (_HINGE, _SLIDE):
                    kind = mujoco.mjtJoint(jtype).name.removeprefix("mjJNT_").lower()
                    raise ValueError(f"joint {jname!r} (body {model.body(b).name!r}) between {base_body!r} and "
                                     f"{ee_site!r} is a {kind} joint; only hinge and slide joints are supported")
                axis = np.asarray(model.jnt_axis[j], dtype=np.float64)
                ref = float(model.qpos0[model.jnt_qposadr[j]])
                # MuJoCo moves the body by M_axis(qpos - ref) about the anchor jnt_pos:
                #   T <- T Trans(p) M_axis(q - ref) Trans(-p),
                # with M_axis(x) = A M_z(x) A^T for a rotation A taking z to the axis, and
                # M_z(q - ref) = M_z(-ref) M_z(q). So joint i's frame is T Trans(p) A M_z(-ref).
                A = np.eye(4)
                A[:3, :3] = _rotation_z_to(axis / np.linalg.norm(axis))
                T_anchor = np.eye(4)
                T_anchor[:3, 3] = model.jnt_pos[j]
                T_ref = np.eye(4)
                if jtype == _HINGE:
                    T_ref[:2, :2] = [[np.cos(ref), np.sin(ref)], [-np.sin(ref), np.cos(ref)]]
                else:
                    T_ref[2, 3] = -ref
                T_prev_joint.append(T_acc @ T_anchor @ A @ T_ref)
                T_acc = A.T @ np.linalg.inv(T_anchor)
                slides.append(jtype == _SLIDE)
                lo, hi = model.jnt_range[j] if model.jnt_limited[j] else (-np.inf, np.inf)
                limits.append((lo, hi))
                names.append(jname)
        if not names:
            raise ValueError(f"no joints between base_body {base_body!r} and site {ee_site!r}")
        T_joint_ee = T_acc @ _T_from_pos_quat(model.site_pos[site_id], model.site_quat[site_id])

        dtype = jnp.zeros(()).dtype  # float64 under jax_enable_x64, else float32
        return cls(
            T_prev_joint=jnp.asarray(np.stack(T_prev_joint), dtype),
            T_joint_ee=jnp.asarray(T_joint_ee, dtype),
            is_slide=jnp.asarray(slides, bool),
            q_limits=jnp.asarray(_round_inwards(np.array(limits, dtype=np.float64), dtype)),
            joint_names=tuple(names),
            base_body=base_body,
            ee_site=ee_site,
        )

    # ---------------------------------------------------------------- public API

    def fk(self, q: jax.Array) -> jax.Array:
        """Forward kinematics.

        Args:
          q: (..., n) joint values, radians (hinge) / metres (slide).

        Returns:
          T_base_ee (..., 4, 4): the site frame in the base body's frame.
        """
        q = self._check_q(q, "q")
        return _batched(_fk_flat, self, q, q.shape[:-1])

    def jacobian(self, q: jax.Array) -> jax.Array:
        """Geometric Jacobian of the site, in the base frame.

        Rows 0-2 map joint velocities to the linear velocity of the site's origin, rows 3-5 to the
        angular velocity of the site frame, both expressed in the base body's frame (MuJoCo's
        ``mj_jacSite`` rotated into the base frame). Column i is joint i.

        Args:
          q: (..., n) joint values.

        Returns:
          J (..., 6, n), m/rad (or unitless for a slide's linear rows) and rad/rad (0 for slides).
        """
        q = self._check_q(q, "q")
        return _batched(_jacobian_flat, self, q, q.shape[:-1])

    def ik(
        self,
        T_base_target: jax.Array,
        key: jax.Array,
        config: IKConfig | None = None,
        q_init: jax.Array | None = None,
    ) -> IKResult:
        """Inverse kinematics for any batch of target poses, joint limits respected.

        Every target is solved from ``config.num_seeds`` seeds drawn uniformly inside the joint
        limits (hinges without limits: [-pi, pi]; slides without limits: +-1 m) from ``key``, the
        same seeds for every target of the batch (so a target's result does not depend on the rest
        of the batch), plus ``q_init`` first when given (warm start; NaN entries are replaced by
        mid-range values), all in parallel. A target stops iterating once one seed has converged to
        rounding. The result is the first such seed (``q_init`` first), else the first that meets both
        tolerances, else, where none does, the one with the smallest error.

        Differentiable with respect to ``T_base_target`` (``jax.grad``, ``jax.jvp``, ``jacfwd``)
        by the implicit function theorem at the solution: ``dq = J^+ (dp, dw)`` with ``J`` the
        Jacobian at ``q`` (joints at a limit held fixed), ``dp`` the target's translation change
        and ``dw`` its rotation change as a base-frame rotation vector. For a redundant arm this is
        the minimum-norm joint motion that follows the target, i.e. the derivative of the solver
        warm-started at the returned ``q``. The derivative is zero where ``ok`` is False.

        Args:
          T_base_target: (..., 4, 4) target poses of the site in the base frame.
          key: a ``jax.random`` key for the seeds.
          config: solver settings; ``IKConfig()`` when None.
          q_init: (..., n) (broadcastable to the targets' batch) warm-start joint values, or None.

        Returns:
          IKResult with fields of shape (..., n) / (...,). Targets that are not finite rigid
          transforms get ``ok`` False, ``status`` :attr:`IKStatus.NON_FINITE_TARGET` or
          :attr:`IKStatus.NOT_RIGID_TARGET` and infinite ``pos_err``/``rot_err`` (there is no
          distance to a non-pose); that happens only inside a program (traced targets).

        Raises:
          ValueError: wrong shapes, a config value out of range, or concrete (not traced) targets
            that hold NaN or inf or are not rigid (:func:`jaxreorient.geometry.check_rigid`,
            naming ``T_base_target`` and the batch index).
        """
        config = IKConfig() if config is None else config
        if not isinstance(config, IKConfig):
            raise ValueError(f"config must be an IKConfig, got {type(config).__name__}")
        config.validate()
        T = jnp.asarray(T_base_target)
        if T.ndim < 2 or T.shape[-2:] != (4, 4):
            raise ValueError(f"T_base_target must have shape (..., 4, 4), got {T.shape}")
        batch = T.shape[:-2]
        B = int(np.prod(batch, dtype=np.int64))
        T_flat = T.astype(self.T_joint_ee.dtype).reshape(B, 4, 4)
        # Concrete targets are checked where they are (one reduction, no copy to the host); the
        # host's check_rigid words the error when one is not a pose.
        if not is_traced(T_base_target) and B and not bool(_all_poses(T_flat)):
            check_rigid(T, "T_base_target", batch=True)
        if q_init is not None:
            q_init = self._check_q(q_init, "q_init")
            try:
                q_init = jnp.broadcast_to(q_init, (*batch, self.num_joints))
            except ValueError:
                raise ValueError(f"q_init of shape {q_init.shape} does not broadcast to the targets' batch "
                                 f"{batch} + ({self.num_joints},)") from None
            q_init = q_init.reshape(-1, self.num_joints)
        key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
        out = _ik_flat(self, T_flat, key, q_init, config)
        return jax.tree.map(lambda x: x.reshape(*batch, *x.shape[1:]), out)

    def _check_q(self, q, what: str) -> jax.Array:
        q = jnp.asarray(q, dtype=self.T_joint_ee.dtype)
        if q.ndim < 1 or q.shape[-1] != self.num_joints:
            raise ValueError(f"{what} must have shape (..., {self.num_joints}) for joints {self.joint_names}, "
                             f"got {q.shape}")
        return q


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class IKConfig:
    """Settings of :meth:`Arm.ik`. Sizes are static (changing them recompiles); the rest are traced."""

    num_seeds: int = dataclasses.field(default=16, metadata={"static": True})
    """Random seeds per target (``q_init``, when given, is one more)."""
    max_iters: int = dataclasses.field(default=16, metadata={"static": True})
    """Most Levenberg-Marquardt iterations per seed; a target stops early once a seed has converged."""
    damping: float = 0.3
    """Initial Levenberg-Marquardt damping, m^2 (added to the diagonal of the normal equations;
    adapted by ``damping_factor``, and scaled down with the error inside the tolerances)."""
    damping_factor: float = 4.0
    """The damping is divided by this after an accepted step and multiplied by it after a rejected one."""
    max_step: float = 1.0
    """Largest change of any one joint per iteration, radians (hinge) or metres (slide)."""
    pos_tol: float = 1e-3
    """Success threshold on the position error, metres."""
    rot_tol: float = float(np.deg2rad(0.5))
    """Success threshold on the rotation error (geodesic angle), radians."""
    rot_weight: float = 0.2
    """Weight of the rotation error against the position error, metres per radian."""

    def validate(self) -> None:
        """Raise ValueError naming the first out-of-range field (checked only where concrete)."""
        for name in ("num_seeds", "max_iters"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"IKConfig.{name} must be an int >= 1, got {v!r}")
        for name, lo_ok in (("damping", 0.0), ("damping_factor", 1.0), ("max_step", 0.0), ("pos_tol", 0.0),
                            ("rot_tol", 0.0), ("rot_weight", 0.0)):
            v = getattr(self, name)
            if isinstance(v, jax.core.Tracer):
                continue
            v = np.asarray(v)
            if v.shape != () or not np.isfinite(v) or not v > lo_ok:
                raise ValueError(f"IKConfig.{name} must be a finite scalar > {lo_ok}, got {v!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class IKResult:
    """Output of :meth:`Arm.ik`; every field is finite.

    Attributes:
      q: (..., n) joint values inside the limits, always finite (meaningless where the target is
        not a finite rigid transform).
      ok: (...,) True where both errors are within the tolerances and the target was a finite
        rigid transform (``status == IKStatus.OK``).
      pos_err: (...,) distance between the site and the target position, metres; inf where the
        target is not a finite rigid transform, never NaN.
      rot_err: (...,) angle between the site and the target orientation, radians; inf where the
        target is not a finite rigid transform, never NaN.
      status: (...,) int32 :class:`IKStatus` code.
    """

    q: jax.Array
    ok: jax.Array
    pos_err: jax.Array
    rot_err: jax.Array
    status: jax.Array


# --------------------------------------------------------------------------------------------
# MJCF helpers (numpy, host side)
# --------------------------------------------------------------------------------------------


def _load_model(xml_or_path: Any) -> mujoco.MjModel:
    if isinstance(xml_or_path, mujoco.MjModel):
        return xml_or_path
    try:
        if isinstance(xml_or_path, str) and xml_or_path.lstrip().startswith("<"):
            return mujoco.MjModel.from_xml_string(xml_or_path)
        path = os.fspath(xml_or_path)
    except TypeError:
        raise ValueError(f"xml_or_path must be MJCF text, a path or an MjModel, "
                         f"got {type(xml_or_path).__name__}") from None
    if not os.path.isfile(path):
        raise ValueError(f"MJCF file {path!r} does not exist")
    try:
        return mujoco.MjModel.from_xml_path(path)
    except Exception as e:  # MuJoCo raises ValueError or its own error types for XML errors
        raise ValueError(f"MJCF file {path!r} does not compile: {e}") from e


def _round_inwards(limits: np.ndarray, dtype) -> np.ndarray:
    """(n, 2) limits in ``dtype``, rounded towards the inside so that a q clipped to them in that
    precision is inside the exact limits too."""
    out = limits.astype(dtype)
    lo, hi = out[:, 0], out[:, 1]
    lo = np.where(lo < limits[:, 0], np.nextafter(lo, np.array(np.inf, dtype)), lo)
    hi = np.where(hi > limits[:, 1], np.nextafter(hi, np.array(-np.inf, dtype)), hi)
    return np.stack([lo, hi], axis=1)


def _rotation_z_to(axis: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) whose z column is the unit ``axis`` (identity when the axis is +z)."""
    if np.allclose(axis, [0.0, 0.0, 1.0]):
        return np.eye(3)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, axis)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(axis, x), axis], axis=1)


def _T_from_pos_quat(pos, quat_wxyz) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat_wxyz, dtype=np.float64))
    T = np.eye(4)
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = pos
    return T


# --------------------------------------------------------------------------------------------
# Kernels for one configuration / one target
# --------------------------------------------------------------------------------------------


def _joint_unroll() -> int | bool:
    """How far to unroll the loop over joints: fully on accelerators, where the unrolled chain fuses
    into a few kernels per IK iteration; not at all on CPU, where XLA compiles the unrolled chain
    about 8 times slower and runs it no faster."""
    return jax.default_backend() != "cpu"


def fk_joint_frames(arm: Arm, q: jax.Array):
    """Every joint's moving frame for one q (n,): R_base_joint (n, 3, 3) and p_base_joint (n, 3), the
    frame of joint i after it moved (the frame the bodies it carries are fixed in), and the site pose
    R_base_ee (3, 3), p_base_ee (3,). :func:`fk_frames` is this chain's scan too."""
    R_moved, p_moved, _, _ = _joint_scan(arm, q)
    T = arm.T_joint_ee.astype(q.dtype)
    R, p = R_moved[-1], p_moved[-1]
    return R_moved, p_moved, _mm(R, T[:3, :3]), p + _mv(R, T[:3, 3])


def _joint_scan(arm: Arm, q: jax.Array):
    """The chain's one scan: moving frames (n, 3, 3), (n, 3), joint axes (n, 3) and anchors (n, 3)."""

    def joint(carry, x):
        R, p = carry  # pose of joint i-1's moving frame in the base frame
        T_prev_joint, slide, q_i = x
        p = p + _mv(R, T_prev_joint[:3, 3])
        R = _mm(R, T_prev_joint[:3, :3])
        x_axis, y_axis, z_axis = R[:, 0], R[:, 1], R[:, 2]
        # Hinge: R Rz(q); slide: move along z. Both branches are cheap elementwise math.
        c, s = jnp.cos(q_i), jnp.sin(q_i)
        R_turned = jnp.stack([c * x_axis + s * y_axis, c * y_axis - s * x_axis, z_axis], axis=1)
        R_moved = jnp.where(slide, R, R_turned)
        p_moved = jnp.where(slide, p + z_axis * q_i, p)
        return (R_moved, p_moved), (R_moved, p_moved, z_axis, p)

    init = (jnp.eye(3, dtype=q.dtype), jnp.zeros(3, q.dtype))
    xs = (arm.T_prev_joint.astype(q.dtype), arm.is_slide, q)
    _, out = jax.lax.scan(joint, init, xs, unroll=_joint_unroll())
    return out


def fk_frames(arm: Arm, q: jax.Array):
    """Site pose and joint frames for one q (n,): the FK kernel of one configuration (vmap it).

    Returns:
      R_base_ee (3, 3), p_base_ee (3,), z_base_joint (n, 3) joint axes and p_base_joint (n, 3)
      joint anchors in the base frame.
    """
    R_moved, p_moved, z_joint, p_joint = _joint_scan(arm, q)
    T = arm.T_joint_ee.astype(q.dtype)
    R, p = R_moved[-1], p_moved[-1]
    return _mm(R, T[:3, :3]), p + _mv(R, T[:3, 3]), z_joint, p_joint


def _jacobian_from_frames(arm: Arm, p_ee, z_joint, p_joint) -> jax.Array:
    """(6, n) geometric Jacobian from the frames of :func:`fk_frames`."""
    lin_hinge = _cross(z_joint, p_ee - p_joint)
    slide = arm.is_slide[:, None]
    lin = jnp.where(slide, z_joint, lin_hinge)
    ang = jnp.where(slide, 0.0, z_joint)
    return jnp.concatenate([lin, ang], axis=-1).T


def _fk_kernel(arm: Arm, q):
    R, p, _, _ = fk_frames(arm, q)
    return make_T(R, p)


def _jacobian_kernel(arm: Arm, q):
    _, p, z, pj = fk_frames(arm, q)
    return _jacobian_from_frames(arm, p, z, pj)


@jax.jit
def _fk_flat(arm: Arm, q):
    return jax.vmap(_fk_kernel, in_axes=(None, 0))(arm, q)


@jax.jit
def _jacobian_flat(arm: Arm, q):
    return jax.vmap(_jacobian_kernel, in_axes=(None, 0))(arm, q)


def _batched(fn, arm: Arm, q, batch):
    """Run a jitted (B, n) function on q (..., n): one compile per flat batch size."""
    out = fn(arm, q.reshape(-1, q.shape[-1]))
    return out.reshape(*batch, *out.shape[1:])


def _residual(arm: Arm, q, R_target, p_target):
    """Pose error of one q: e (6,) = (p_target - p_ee, log(R_target R_ee^T)) in the base frame,
    and the Jacobian (6, n)."""
    R, p, z, pj = fk_frames(arm, q)
    e_pos = p_target - p
    e_rot = log_so3(_mm(R_target, R.T))
    return jnp.concatenate([e_pos, e_rot]), _jacobian_from_frames(arm, p, z, pj)


def _lm_step(J, e, w, lam, max_step):
    """Damped least-squares step minimising |W^1/2 (J dq - e)|^2 + lam |dq|^2, W = diag(w) (6,),
    scaled so that every |dq_i| <= max_step."""
    n = J.shape[-1]
    if n > 6:
        # Redundant arm: J^T W J is singular, so solve the well-conditioned 6x6 dual instead,
        # dq = Js^T (Js Js^T + lam I)^-1 es with Js = W^1/2 J, es = W^1/2 e (same minimiser).
        sw = jnp.sqrt(w)
        Js, es = J * sw[:, None], e * sw
        A = sum(Js[:, k][:, None] * Js[:, k][None, :] for k in range(n)) + lam * jnp.eye(6, dtype=J.dtype)
        y = _spd_solve(A, es)
        dq = sum(Js[k] * y[k] for k in range(6))
    else:
        Jw = J * w[:, None]
        A = sum(Jw[k][:, None] * J[k][None, :] for k in range(6)) + lam * jnp.eye(n, dtype=J.dtype)
        dq = _spd_solve(A, sum(Jw[k] * e[k] for k in range(6)))
    # Scale the whole step (rather than clipping joints separately) to keep its direction.
    scale = jnp.minimum(1.0, max_step / jnp.maximum(jnp.max(jnp.abs(dq)), jnp.finfo(dq.dtype).tiny))
    return dq * scale


def _project_limits(q, lo, hi, is_slide):
    """Nearest point of q (n,) inside the limits, for hinges measured round the circle.

    Returns the projected q and a mask of the joints clamped to the limit they crossed (a hinge
    that wraps round to an equivalent angle, or onto its other limit, is not clamped).
    """
    inside = (q >= lo) & (q <= hi)
    two_pi = 2.0 * jnp.pi
    # Hinge: r is q's equivalent angle in [lo, lo + 2 pi); past hi, the nearer of hi and lo + 2 pi.
    r = lo + jnp.mod(q - lo, two_pi)
    near_hi = (r - hi) <= (lo + two_pi - r)
    circ = jnp.where(r <= hi, r, jnp.where(near_hi, hi, lo))
    clip = jnp.clip(q, lo, hi)
    hinge_ok = ~is_slide & jnp.isfinite(lo) & jnp.isfinite(hi)
    q_proj = jnp.where(inside, q, jnp.where(hinge_ok, circ, clip))
    clamped = ~inside & (q_proj == clip)
    return q_proj, clamped


def _lm_init(seeds, config: IKConfig):
    """The Levenberg-Marquardt state of seeds (S, n) before their first iteration, which only
    evaluates them (infinite cost: always accepted): (q, e, J, cost, q_try, lam, polished)."""
    S, n = seeds.shape
    dtype = seeds.dtype
    return (seeds, jnp.zeros((S, 6), dtype), jnp.zeros((S, 6, n), dtype), jnp.full(S, jnp.inf, dtype), seeds,
            jnp.full(S, config.damping * config.damping_factor, dtype), jnp.zeros(S, bool))


def _lm_iteration(arm: Arm, state, R_t, p_t, config: IKConfig):
    """One Levenberg-Marquardt iteration of every seed of ``state`` (:func:`_lm_init`) towards the
    finite target (R_t (3, 3), p_t (3,)), in lock step; the state after it."""
    lo, hi = arm.q_limits[:, 0], arm.q_limits[:, 1]
    dtype = p_t.dtype
    w = jnp.concatenate([jnp.ones(3, dtype), jnp.full(3, config.rot_weight, dtype) ** 2])
    # Keeps the damped normal equations positive definite in the working precision.
    damping_floor = max(1e-12, 100 * float(jnp.finfo(dtype).eps))
    polish = _POLISH * float(np.sqrt(jnp.finfo(dtype).eps))
    cost_tol = config.pos_tol**2 + config.rot_weight**2 * config.rot_tol**2

    def below(e, scale):
        pos_ok = jnp.sum(e[:3] ** 2) <= (scale * config.pos_tol) ** 2
        return pos_ok & (jnp.sum(e[3:] ** 2) <= (scale * config.rot_tol) ** 2)

    def seed_step(state):
        # One FK per iteration: evaluate the point proposed last time, keep it if it lowers the
        # cost (else raise the damping), then propose the next point from the best one.
        q, e, J, cost, q_try, lam, done = state
        e_try, J_try = _residual(arm, q_try, R_t, p_t)
        cost_try = jnp.sum(w * e_try * e_try)
        accept = cost_try < cost  # never NaN: the target and q_try are finite
        pick = lambda a, b: jnp.where(accept, a, b)
        q, e, J, cost = pick(q_try, q), pick(e_try, e), pick(J_try, J), pick(cost_try, cost)
        lam = jnp.clip(jnp.where(accept, lam / config.damping_factor, lam * config.damping_factor), 1e-7, 1e6)
        done = below(e, polish)
        # Inside the tolerances the damping shrinks with the error, so the last steps are
        # Gauss-Newton and converge quadratically.
        mu = lam * jnp.minimum(1.0, cost / cost_tol) + damping_floor
        # Joint limits: a step past a limit is projected back onto the allowed arc (for a hinge
        # possibly onto the far limit, the short way round the circle); joints that end up
        # clamped are held and the step is re-solved over the others, so the arm slides along
        # the limit instead of stalling on it.
        _, held = _project_limits(q + _lm_step(J, e, w, mu, config.max_step), lo, hi, arm.is_slide)
        q_try, _ = _project_limits(q + _lm_step(J * ~held, e, w, mu, config.max_step), lo, hi, arm.is_slide)
        return q, e, J, cost, q_try, lam, done

    return jax.vmap(seed_step)(state)


def _solve_target(arm: Arm, T_target, seeds, config: IKConfig):
    """Levenberg-Marquardt from each of the seeds (S, n) for one finite target (4, 4), in lock step,
    until one seed is polished (errors far below the tolerances) or ``max_iters`` iterations.

    Returns, per seed, the best point found: q (S, n), its pose error e (S, 6) (see
    :func:`_residual`), its Jacobian J (S, 6, n), its weighted squared error (S,) and whether it
    is polished (S,); and the iterations run () (``scripts/ik_iterations.py`` counts them).
    """
    R_t, p_t = T_target[:3, :3], T_target[:3, 3]
    step_all = lambda state: _lm_iteration(arm, state, R_t, p_t, config)

    def cond(carry):
        it, state = carry
        return (it <= config.max_iters) & ~jnp.any(state[-1])

    def body(carry):
        it, state = carry
        return it + 1, step_all(state)

    state0 = _lm_init(seeds, config)
    if _jax_setup.fixed_trip_loops():
        def fixed_body(_, carry):
            # Once a seed is polished the state is frozen, as the early stop leaves it.
            it, state = carry
            stop = jnp.any(state[-1])
            return jnp.where(stop, it, it + 1), jax.tree.map(lambda old, new: jnp.where(stop, old, new), state,
                                                             step_all(state))

        it, (q, e, J, cost, _, _, done) = jax.lax.fori_loop(0, config.max_iters + 1, fixed_body, (jnp.int32(0), state0))
    else:
        it, (q, e, J, cost, _, _, done) = jax.lax.while_loop(cond, body, (jnp.int32(0), state0))
    return q, e, J, cost, done, it


def _choose_seed(e_all, cost, polished, config: IKConfig):
    """The result among the seeds' best points (S, ...): the first polished seed that meets the
    tolerances, else the first that meets them (``q_init`` is seed 0), else the lowest cost.
    Returns its index (), whether it meets the tolerances (), its position (m) and rotation (rad) errors."""
    pos_err = _norm(e_all[:, :3])
    rot_err = _norm(e_all[:, 3:])  # |log(R_target R_ee^T)| is the geodesic angle
    ok_all = (pos_err <= config.pos_tol) & (rot_err <= config.rot_tol)
    rank = jnp.where(polished & ok_all, 0, jnp.where(ok_all, 1, 2))
    best = jnp.where(jnp.any(ok_all), jnp.argmin(rank), jnp.argmin(cost))
    return best, ok_all[best], pos_err[best], rot_err[best]


def _target_status(T_target, atol: float = _TRACED_RIGID_ATOL) -> jax.Array:
    """() int32: OK, or NON_FINITE_TARGET / NOT_RIGID_TARGET for a target that is not a pose
    (rotation block off orthonormal or last row off [0, 0, 0, 1] by more than ``atol``)."""
    finite = jnp.all(jnp.isfinite(T_target))
    T = jnp.where(finite, T_target, jnp.eye(4, dtype=T_target.dtype))
    R = T[:3, :3]
    ortho = jnp.max(jnp.abs(_mm(R.T, R) - jnp.eye(3, dtype=R.dtype)))
    det = jnp.sum(R[:, 0] * _cross(R[:, 1], R[:, 2]))
    last_row = jnp.max(jnp.abs(T[3] - jnp.array([0.0, 0.0, 0.0, 1.0], T.dtype)))
    rigid = (ortho <= atol) & (det > 0) & (last_row <= atol)
    return jnp.where(~finite, jnp.int32(IKStatus.NON_FINITE_TARGET),
                     jnp.where(rigid, jnp.int32(IKStatus.OK), jnp.int32(IKStatus.NOT_RIGID_TARGET)))


@jax.jit
def _all_poses(T_flat) -> jax.Array:
    """() bool: every (B, 4, 4) target is a finite rigid transform to the host check's tolerance."""
    status = jax.vmap(lambda T: _target_status(T, ROTATION_ATOL))(T_flat)
    return jnp.all(status == IKStatus.OK)


def _ik_one_primal(arm: Arm, T_target, seeds, config: IKConfig):
    """One target (4, 4) with seeds (S, n) -> (q (n,), ok (), pos_err (), rot_err (), status (), J (6, n))."""
    target_status = _target_status(T_target)
    pose = target_status == IKStatus.OK
    T_safe = jnp.where(pose, T_target, jnp.eye(4, dtype=T_target.dtype))  # flagged by the status
    q_all, e_all, J_all, cost, polished, _ = _solve_target(arm, T_safe, seeds, config)
    best, ok, pos_err, rot_err = _choose_seed(e_all, cost, polished, config)
    ok = ok & pose
    status = jnp.where(pose, jnp.where(ok, jnp.int32(IKStatus.OK), jnp.int32(IKStatus.NOT_REACHED)), target_status)
    inf = jnp.asarray(jnp.inf, pos_err.dtype)
    return q_all[best], ok, jnp.where(pose, pos_err, inf), jnp.where(pose, rot_err, inf), status, J_all[best]


def _norm(v):
    """Norm over the last axis with a zero (not NaN) gradient at zero."""
    sq = jnp.sum(v * v, axis=-1)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


@jax.custom_jvp
def _ik_one(arm: Arm, T_target, seeds, config: IKConfig):
    return _ik_one_primal(arm, T_target, seeds, config)[:5]


@_ik_one.defjvp
def _ik_one_jvp(primals, tangents):
    arm, T_target, seeds, config = primals
    dT = tangents[1]
    q, ok, pos_err, rot_err, status, J = _ik_one_primal(arm, T_target, seeds, config)
    # Implicit function theorem at the solution: J dq = (dp, dw), dw = vee(dR R^T).
    finite = jnp.all(jnp.isfinite(T_target))
    R_t = jnp.where(finite, T_target[:3, :3], jnp.eye(3, dtype=T_target.dtype))
    dT = jnp.where(finite, dT, 0.0)
    W = dT[:3, :3] @ R_t.T
    dw = 0.5 * jnp.stack([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])
    dx = jnp.concatenate([dT[:3, 3], dw])
    lo, hi = arm.q_limits[:, 0], arm.q_limits[:, 1]
    eps = 1e-6 * (1.0 + jnp.abs(q))
    free = (q > lo + eps) & (q < hi - eps)  # joints at a limit stay there
    wr = jnp.concatenate([jnp.ones(3, q.dtype), jnp.full(3, config.rot_weight, q.dtype)])
    Jw = wr[:, None] * J * free[None, :]
    dq = jnp.linalg.pinv(Jw) @ (wr * dx)
    dq = jnp.where(ok, dq * free, 0.0)
    zeros = jnp.zeros_like(pos_err)
    float0 = lambda x: np.zeros(x.shape, jax.dtypes.float0)
    return (q, ok, pos_err, rot_err, status), (dq, float0(ok), zeros, zeros, float0(status))


@full_precision
def ik_sensitivity(arm: Arm, q: jax.Array, rot_weight) -> jax.Array:
    """(n, 6) d q / d x of inverse kinematics at the solution q (n,), for one target.

    ``x = (p, w)``: the target's translation and a base-frame rotation vector of its orientation
    change (``dR R^T``). This is the derivative :meth:`Arm.ik` defines by the implicit function
    theorem where it succeeds (minimum-norm joint motion with weights (1, 1, 1, rot_weight x 3),
    joints at a limit held), as a matrix, for one q; where the target is out of reach it is the
    Gauss-Newton approximation of how the nearest miss moves (:meth:`Arm.ik` reports 0 there).
    Used by the grasp search (:mod:`jaxreorient.planning.grasp_search`), which needs a derivative also at
    waypoints that miss their target. Not differentiable itself (a stop-gradient is applied).
    """
    q = jax.lax.stop_gradient(q)
    J = _jacobian_kernel(arm, q)
    lo, hi = arm.q_limits[:, 0], arm.q_limits[:, 1]
    eps = 1e-6 * (1.0 + jnp.abs(q))
    free = (q > lo + eps) & (q < hi - eps)  # as in Arm.ik's derivative: joints at a limit stay there
    wr = jnp.concatenate([jnp.ones(3, q.dtype), jnp.full(3, rot_weight, q.dtype)])
    return free[:, None] * jnp.linalg.pinv(wr[:, None] * J * free[None, :]) * wr[None, :]


def _seed_box(arm: Arm):
    """Per joint, the range (lo (n,), hi (n,)) random seeds are drawn from: the limits, or for
    joints without them a full turn (hinges) or +-``_UNLIMITED_SLIDE_SEED`` m (slides)."""
    lo, hi = arm.q_limits[:, 0], arm.q_limits[:, 1]
    default = jnp.where(arm.is_slide, _UNLIMITED_SLIDE_SEED, jnp.pi).astype(lo.dtype)
    return jnp.where(jnp.isfinite(lo), lo, -default), jnp.where(jnp.isfinite(hi), hi, default)


def _random_seeds(arm: Arm, key, num: int):
    """(num, n) seeds drawn uniformly from :func:`_seed_box` with ``key``."""
    seed_lo, seed_hi = _seed_box(arm)
    u = jax.random.uniform(key, (num, arm.num_joints), dtype=seed_lo.dtype)
    return seed_lo + u * (seed_hi - seed_lo)


def _warm_seed(arm: Arm, q_init):
    """The warm-start seed (n,) from ``q_init`` (n,): inside the limits, NaN entries at mid-range."""
    seed_lo, seed_hi = _seed_box(arm)
    mid = 0.5 * (seed_lo + seed_hi)
    return jnp.clip(jnp.where(jnp.isfinite(q_init), q_init, mid), arm.q_limits[:, 0], arm.q_limits[:, 1])


@jax.jit
def _ik_flat(arm: Arm, T_target, key, q_init, config: IKConfig):
    """(B, 4, 4) targets, optional (B, n) q_init -> IKResult with leading axis B."""
    B = T_target.shape[0]
    # The same seeds for every target: a target's result does not depend on the rest of the batch.
    seeds = jnp.broadcast_to(_random_seeds(arm, key, config.num_seeds), (B, config.num_seeds, arm.num_joints))
    if q_init is not None:
        seeds = jnp.concatenate([jax.vmap(lambda q: _warm_seed(arm, q))(q_init)[:, None, :], seeds], axis=1)
    q, ok, pos_err, rot_err, status = jax.vmap(_ik_one, in_axes=(None, 0, 0, None))(arm, T_target, seeds, config)
    return IKResult(q=q, ok=ok, pos_err=pos_err, rot_err=rot_err, status=status)


def ik_along_path(arm: Arm, T_base_targets, keys, q_first, config: IKConfig, stop_at_failure: bool = True,
                  active=True):
    """IK of one path's waypoints 1..W-1 (a kernel for one path: ``vmap`` it), each warm-started
    from the one before, in ONE loop of Levenberg-Marquardt iterations that moves on to the next
    waypoint as soon as one is done: under ``vmap`` a path costs its own iterations, not the sum
    over waypoints of the slowest path's.

    Each waypoint ``w`` is solved as ``arm.ik(T_base_targets[w], keys[w], config,
    q_init=q[w - 1])`` solves it (the same seeds, iterations, stop rule and choice among seeds);
    waypoint 0 is given (``q_first`` (n,), its solution). With ``stop_at_failure`` the path is not
    solved past its first waypoint that misses: those after it keep its q and are not ok. With
    ``active`` (traced bool) False nothing is solved (every q is ``q_first``, nothing ok). The
    result carries no derivative (its inputs are held constant).

    Args:
      T_base_targets: (W, 4, 4) site targets in the base frame (W >= 2).
      keys: (W,) ``jax.random`` keys, one per waypoint (key 0 unused).
      q_first: (n,) the solution at waypoint 0.

    Returns:
      q (W, n) (``q_first`` first) and ok (W-1,) of waypoints 1..W-1.
    """
    W, n = T_base_targets.shape[0], arm.num_joints
    # A while loop has no reverse-mode derivative; callers take theirs elsewhere (ik_sensitivity).
    T_base_targets, q_first = jax.lax.stop_gradient(T_base_targets), jax.lax.stop_gradient(q_first)
    status = jax.vmap(_target_status)(T_base_targets[1:])
    pose = status == IKStatus.OK
    T_safe = jnp.where(pose[:, None, None], T_base_targets[1:], jnp.eye(4, dtype=T_base_targets.dtype))
    seeds_rand = jax.vmap(lambda k: _random_seeds(arm, k, config.num_seeds))(keys[1:])  # (W-1, S-1, n)

    def seeds_for(j, q_prev):
        return jnp.concatenate([_warm_seed(arm, q_prev)[None], seeds_rand[j]])

    def body(state):
        j, it, lm, q_path, ok_path, _ = state
        lm = _lm_iteration(arm, lm, T_safe[j, :3, :3], T_safe[j, :3, 3], config)
        it = it + 1
        finished = jnp.any(lm[-1]) | (it > config.max_iters)
        best, ok, _, _ = _choose_seed(lm[1], lm[3], lm[-1], config)
        q_best, ok = lm[0][best], ok & pose[j]
        q_path = jnp.where(finished, q_path.at[j + 1].set(q_best), q_path)
        ok_path = jnp.where(finished, ok_path.at[j].set(ok), ok_path)
        stop = finished & ((j == W - 2) | (stop_at_failure & ~ok))
        advance = finished & ~stop
        j_next = jnp.minimum(j + 1, W - 2)
        lm_next = _lm_init(seeds_for(j_next, q_best), config)
        lm = jax.tree.map(lambda new, old: jnp.where(advance, new, old), lm_next, lm)
        return jnp.where(advance, j_next, j), jnp.where(advance, 0, it), lm, q_path, ok_path, stop

    q_path0 = jnp.broadcast_to(q_first, (W, n)).astype(q_first.dtype)
    state0 = (jnp.int32(0), jnp.int32(0), _lm_init(seeds_for(0, q_first), config), q_path0,
              jnp.zeros(W - 1, bool), ~jnp.asarray(active, bool))
    if _jax_setup.fixed_trip_loops():
        def fixed_body(_, state):
            return jax.tree.map(lambda old, new: jnp.where(state[-1], old, new), state, body(state))

        j, _, _, q_path, ok_path, _ = jax.lax.fori_loop(0, (W - 1) * (config.max_iters + 1), fixed_body, state0)
    else:
        j, _, _, q_path, ok_path, _ = jax.lax.while_loop(lambda s: ~s[-1], body, state0)
    # Waypoints past the one the path stopped at keep its q.
    q_path = jnp.where((jnp.arange(W) > j + 1)[:, None], q_path[j + 1], q_path)
    return q_path, ok_path
