"""The simulated world: MuJoCo physics and EGL rendering of one object on a table beside a 7-DoF arm.

This is one implementation of the world protocol of :mod:`jaxreorient.world`; the library
itself never imports ``sim``.
"""

from __future__ import annotations

import os
import sys
import weakref

if sys.platform.startswith("linux"):
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the mujoco import

import mujoco
import numpy as np

from jaxreorient.geometry import check_rigid, matrix_from_quat_wxyz, quat_wxyz_from_matrix
from jaxreorient.world import Frame
from sim import arm as arm_mod
from sim.camera import T_world_cvcam_from_mujoco, intrinsics_from_fovy
from sim.objects import DEFAULT_OBJECT, NOMINAL_XY, SimObject, make_object
from sim.scene import CAMERA_NAME, OBJECT_BODY, TABLE_CENTRE_XY, TABLE_HALF_EXTENT, CameraConfig, build_scene_xml

__all__ = ["SimWorld", "CameraConfig"]

BELOW_TABLE_TOL = 1e-3  # metres a pose may reach below the table top (contact penetration)


class SimWorld:
    """One object on the table, the arm, and the head camera.

    Args:
      object_name: one of :data:`sim.objects.OBJECT_NAMES`, or a :class:`SimObject` (e.g. an object
        from a file, :func:`sim.mesh_objects.sim_object_from_card`).
      camera: the head camera (resolution, field of view, placement).
      timestep: physics step in seconds.
    """

    def __init__(self, object_name: str | SimObject = DEFAULT_OBJECT, camera: CameraConfig | None = None, timestep: float = 0.002,
                 slip=None, seed: int = 0, grasp=None):
        from sim.execution import GraspModel, SlipModel

        self.slip = slip if slip is not None else SlipModel()
        self.grasp = grasp if grasp is not None else GraspModel()
        """How the fingers hold the object (:class:`sim.execution.GraspModel`: gated weld or friction)."""
        if not isinstance(self.grasp, GraspModel):
            raise ValueError(f"grasp must be a sim.execution.GraspModel, got {type(self.grasp).__name__}")
        self.record_phases: tuple[str, ...] = ()  # phases whose camera image execute() keeps
        self.record_trajectory = False
        """Whether execute() reports the joint angles and the object's pose after every physics step
        (its report's ``"trajectory"``; for logs: memory grows with it)."""
        self.image_rate_hz = 0.0
        """Camera images per simulated second that execute() renders while the arm moves (its report's
        ``"images"``, beside the phase pictures of ``record_phases``); 0: none."""
        self.rng = np.random.default_rng(seed)
        if not (0.0 < float(timestep) <= 0.01):
            raise ValueError(f"timestep must lie in (0, 0.01] seconds, got {timestep!r}")
        self.obj: SimObject = object_name if isinstance(object_name, SimObject) else make_object(object_name)
        self.spec = self.obj.spec
        self.camera = camera if camera is not None else CameraConfig()
        xml, assets = build_scene_xml(self.obj, self.camera, timestep)
        self.model = mujoco.MjModel.from_xml_string(xml, assets)
        self.data = mujoco.MjData(self.model)
        self._obj_body = self.model.body(OBJECT_BODY).id
        self._obj_qadr = self.model.jnt_qposadr[self.model.body_jntadr[self._obj_body]]
        self._obj_dadr = self.model.jnt_dofadr[self.model.body_jntadr[self._obj_body]]
        self._cam = self.model.camera(CAMERA_NAME).id
        self.object_geom_ids = np.flatnonzero(self.model.geom_bodyid == self._obj_body)
        self.table_geom_id = self.model.geom("table").id
        arm_bodies = [b for b in range(self.model.nbody) if self._below(b, self.model.body(arm_mod.BASE_BODY).id)]
        self.arm_geom_ids = np.array([g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] in arm_bodies
                                      and (self.model.geom_contype[g] or self.model.geom_conaffinity[g])])
        """The arm's colliding geoms (the links, the hand and the fingers)."""
        self.finger_geom_ids = np.array([self.model.body(f).geomadr[0] for f in arm_mod.FINGER_JOINTS])
        """(2,) the left and the right finger's pad."""
        self._arm_qadr = np.array([self.model.jnt_qposadr[self.model.joint(n).id] for n in arm_mod.joint_names()])
        self.trajectory_joint_names = (*arm_mod.joint_names(), "finger_left", "finger_right")
        """Joints of the report's ``"trajectory"``: the arm's, then the fingers' (slides, metres)."""
        self._traj_qadr = np.array([self.model.jnt_qposadr[self.model.joint(n).id] for n in self.trajectory_joint_names])
        self._ee_site = self.model.site(arm_mod.EE_SITE).id
        self._renderer: mujoco.Renderer | None = None
        self.K = intrinsics_from_fovy(self.camera.fovy_deg, self.camera.width, self.camera.height)
        self.reset(self.spec.T_world_obj_nominal)

    def _below(self, b: int, root: int) -> bool:
        """Whether body b lies in the subtree of body ``root`` (itself included)."""
        while b > 0 and b != root:
            b = int(self.model.body_parentid[b])
        return b == root

    # ---- state -----------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def T_world_cam(self) -> np.ndarray:
        """(4, 4) the head camera in the OpenCV convention (fixed camera: constant)."""
        return T_world_cvcam_from_mujoco(self.data.cam_xpos[self._cam], self.data.cam_xmat[self._cam])

    def object_pose(self) -> np.ndarray:
        """(4, 4) the true ``T_world_obj`` (ground truth, for tests and metrics)."""
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[self._obj_body].reshape(3, 3)
        T[:3, 3] = self.data.xpos[self._obj_body]
        return T

    def object_speed(self) -> tuple[float, float]:
        """(linear m/s, angular rad/s) of the object."""
        v = self.data.qvel[self._obj_dadr:self._obj_dadr + 6]
        return float(np.linalg.norm(v[:3])), float(np.linalg.norm(v[3:]))

    def arm_q(self) -> np.ndarray:
        return self.data.qpos[self._arm_qadr].copy()

    def joint_positions(self) -> np.ndarray:
        """(9,) the values of :attr:`trajectory_joint_names` now: the arm's angles (radians) and the
        fingers' openings (metres)."""
        return self.data.qpos[self._traj_qadr].copy()

    def set_arm(self, q: np.ndarray) -> None:
        """Put the arm at joint angles ``q`` (7,) radians and hold it there."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise ValueError(f"arm configuration must be 7 finite angles, got {q!r}")
        lo, hi = arm_mod.PANDA_LIMITS.T
        if np.any(q < lo - 1e-9) or np.any(q > hi + 1e-9):
            raise ValueError(f"arm configuration {np.round(q, 4).tolist()} is outside the joint limits")
        self.data.qpos[self._arm_qadr] = q
        self.data.qvel[:] = 0.0
        self.data.ctrl[:7] = q
        mujoco.mj_forward(self.model, self.data)

    def validate_object_pose(self, T_world_obj: np.ndarray) -> np.ndarray:
        """Check a requested object pose: rigid, finite, on the table, not below its top."""
        T = check_rigid(T_world_obj, "T_world_obj")
        corners_world = self.spec.bbox_corners_obj() @ T[:3, :3].T + T[:3, 3]
        lowest = corners_world[:, 2].min()
        if lowest < -BELOW_TABLE_TOL:
            raise ValueError(
                f"object pose puts the bounding box {1000 * -lowest:.1f} mm below the table top "
                f"(lowest corner z = {lowest:.4f} m); translation {T[:3, 3].round(4).tolist()}"
            )
        centre = 0.5 * (corners_world.max(0) + corners_world.min(0))
        if np.any(np.abs(centre[:2] - TABLE_CENTRE_XY) > TABLE_HALF_EXTENT):
            raise ValueError(f"object centre {centre[:2].round(3).tolist()} m is off the table")
        return T

    def set_object_pose(self, T_world_obj: np.ndarray) -> None:
        """Teleport the object to ``T_world_obj`` (4, 4) at rest."""
        T = self.validate_object_pose(T_world_obj)
        a = self._obj_qadr
        self.data.qpos[a:a + 3] = T[:3, 3]
        self.data.qpos[a + 3:a + 7] = quat_wxyz_from_matrix(T[:3, :3], xp=np)
        self.data.qvel[self._obj_dadr:self._obj_dadr + 6] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def reset(self, T_world_obj: np.ndarray | None = None, *, seed: int | None = None, settle: bool = True) -> np.ndarray:
        """Start over: arm at home, object at ``T_world_obj`` or, given ``seed`` instead, dropped from a
        random orientation near the workspace centre and left to settle into a random resting pose.

        Returns the object's pose (4, 4) after the reset.
        """
        if (T_world_obj is None) == (seed is None):
            raise ValueError("reset needs exactly one of T_world_obj or seed")
        mujoco.mj_resetData(self.model, self.data)
        self.data.eq_active[:] = 0
        self.set_arm(arm_mod.PANDA_HOME)
        if T_world_obj is not None:
            self.set_object_pose(T_world_obj)
            return self.object_pose()
        rng = np.random.default_rng(seed)
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q)
        R = R.reshape(3, 3)
        T = np.eye(4)
        T[:3, :3] = R
        centre_obj = 0.5 * self.spec.bbox_size
        xy = NOMINAL_XY + rng.uniform(-0.05, 0.05, size=2)
        corners = self.spec.bbox_corners_obj() @ R.T
        T[:2, 3] = xy - (R @ centre_obj)[:2]
        T[2, 3] = 0.01 - corners[:, 2].min()
        self.set_object_pose(T)
        if settle:
            self.settle()
        return self.object_pose()

    # ---- physics ---------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance physics by ``n`` steps."""
        mujoco.mj_step(self.model, self.data, nstep=int(n))

    def settle(self, max_time: float = 4.0, lin_tol: float = 2e-3, ang_tol: float = 2e-2, hold_time: float = 0.2,
               on_chunk=None) -> float:
        """Step until the object has been still (below both speed tolerances) for ``hold_time``
        seconds, or ``max_time`` seconds pass. Returns the simulated seconds taken. ``on_chunk()``,
        if given, is called after every 0.02 s of physics."""
        t0 = self.data.time
        dt = self.model.opt.timestep
        still, chunk = 0.0, max(1, int(round(0.02 / dt)))
        while self.data.time - t0 < max_time:
            self.step(chunk)
            if on_chunk is not None:
                on_chunk()
            lin, ang = self.object_speed()
            still = still + chunk * dt if (lin < lin_tol and ang < ang_tol) else 0.0
            if still >= hold_time:
                break
        return float(self.data.time - t0)

    # ---- acting ----------------------------------------------------------------------------------
    def execute(self, plan, spec=None, record_phases: tuple[str, ...] | None = None) -> dict:
        """Run a :class:`jaxreorient.planning.Plan` with the arm (grasp slip from ``self.slip``) and
        report what happened: ``ok`` is False when the object ends off the table (``lost``) or far
        (over 30 degrees, ``fell``) from the plan's predicted orientation, i.e. it slipped and fell, or when
        ``"failure"`` is ``"collision"`` (an unexpected contact of the arm with the table or the
        object stopped it) or ``"grasp_missed"`` (the fingers did not both close on the handle: the
        arm backed off; the object may have been pushed). ``"contacts"`` lists the arm's contacts
        (:attr:`sim.execution.ExecutionResult.contacts`), ``"fingers"`` the fingers' contacts at the grasp.

        The report also holds ``"waypoints"`` (the plan as run: ``phase`` (W,), ``joint_names``,
        ``q`` (W, 7) radians, ``T_world_ee`` (W, 4, 4) the hand at each waypoint, ``T_obj_grasp``),
        ``"trajectory"`` when :attr:`record_trajectory` (``t_s`` (N,) simulated seconds since the
        execution began, ``phase`` (N,), ``joint_names`` (:attr:`trajectory_joint_names`), ``q``
        (N, 9), ``T_world_obj`` (N, 4, 4), one sample before the first step and one after every
        physics step) and ``"images"`` (``{"t_s", "phase", "rgb"}`` dicts: the phase pictures and,
        at :attr:`image_rate_hz`, frames while the arm moves)."""
        from sim.execution import execute_plan

        spec = self.spec if spec is None else spec
        record_phases = self.record_phases if record_phases is None else record_phases
        pictures: dict[str, np.ndarray] = {}
        images: list[dict] = []
        samples: dict[str, list] = {"t_s": [], "phase": [], "q": [], "T_world_obj": []}
        t_start = self.data.time
        image_dt = 1.0 / float(self.image_rate_hz) if self.image_rate_hz and self.image_rate_hz > 0 else None
        next_image = [0.0]

        def picture(phase: str) -> np.ndarray:
            rgb = self.render(depth=False, segmentation=False).rgb
            images.append({"t_s": float(self.data.time - t_start), "phase": phase, "rgb": rgb})
            return rgb

        def on_phase(phase: str) -> None:
            if phase in record_phases:
                pictures[phase] = picture(phase)

        def on_control_step(phase: str) -> None:
            t = float(self.data.time - t_start)
            if self.record_trajectory:
                samples["t_s"].append(t)
                samples["phase"].append(phase)
                samples["q"].append(self.data.qpos[self._traj_qadr].copy())
                samples["T_world_obj"].append(self._object_pose_now())
            if image_dt is not None and t >= next_image[0] - 1e-9:
                picture(phase)
                next_image[0] += image_dt

        recording = self.record_trajectory or image_dt is not None
        if recording:
            on_control_step("start")
        res = execute_plan(self, plan.q_waypoints, plan.phases, plan.T_obj_grasp, self.rng, self.slip, on_phase=on_phase,
                           on_control_step=on_control_step if recording else None, grasp=self.grasp,
                           handle_depth_m=spec.handle_depth_m)
        if "settled" in record_phases:
            pictures["settled"] = picture("settled")
        T_pred = plan.T_world_obj_final
        T_act = res.T_world_obj_final
        dev = float(np.degrees(np.arccos(np.clip((np.trace(T_pred[:3, :3].T @ T_act[:3, :3]) - 1) / 2, -1, 1))))
        on_table = bool(T_act[2, 3] > -0.05)
        fell = dev >= 30.0
        ok = on_table and not fell and res.failure is None
        reason = None if ok else (res.failure_detail if res.failure is not None else
                                  "the object left the table" if not on_table else
                                  f"the object fell: it ended {dev:.0f} degrees from the predicted orientation")
        slip_deg = float(np.degrees(np.arctan2(res.T_grasp_slip[2, 1], res.T_grasp_slip[1, 1])))
        report = {"ok": ok, "reason": reason, "lost": not on_table, "fell": fell, "failure": res.failure,
                  "contacts": list(res.contacts),
                  "unexpected_contacts": sum(not c["expected"] for c in res.contacts), "fingers": res.fingers,
                  "deviation_from_prediction_deg": dev, "slip_deg": slip_deg,
                  "slip_mm": float(1000 * res.T_grasp_slip[0, 3]), "max_tracking_err_rad": res.max_tracking_err_rad,
                  "sim_seconds": res.sim_seconds, "snapshots": res.snapshots, "pictures": pictures,
                  "waypoints": {"phase": tuple(plan.phases), "joint_names": tuple(arm_mod.joint_names()),
                                "q": np.array(plan.q_waypoints, np.float64), "T_world_ee": self._ee_poses(plan.q_waypoints),
                                "T_obj_grasp": np.array(plan.T_obj_grasp, np.float64)},
                  "images": images}
        if self.record_trajectory:
            report["trajectory"] = {"t_s": np.array(samples["t_s"]), "phase": tuple(samples["phase"]),
                                    "joint_names": self.trajectory_joint_names, "q": np.array(samples["q"]),
                                    "T_world_obj": np.array(samples["T_world_obj"])}
        return report

    def _object_pose_now(self) -> np.ndarray:
        """(4, 4) the object's pose from its free joint's ``qpos`` (current right after a physics
        step, where ``xpos``/``xmat`` still hold the step's start)."""
        a = self._obj_qadr
        T = np.eye(4)
        T[:3, :3] = matrix_from_quat_wxyz(self.data.qpos[a + 3:a + 7] / np.linalg.norm(self.data.qpos[a + 3:a + 7]), xp=np)
        T[:3, 3] = self.data.qpos[a:a + 3]
        return T

    def _ee_poses(self, q_waypoints) -> np.ndarray:
        """(W, 4, 4) the end-effector site in the world at each (7,) joint configuration (MuJoCo's
        forward kinematics on scratch data; the world's own state is untouched)."""
        if not hasattr(self, "_scratch"):
            self._scratch = mujoco.MjData(self.model)
        d = self._scratch
        out = []
        for q in np.asarray(q_waypoints, np.float64):
            d.qpos[:] = self.data.qpos
            d.qpos[self._arm_qadr] = q
            mujoco.mj_kinematics(self.model, d)
            T = np.eye(4)
            T[:3, :3] = d.site_xmat[self._ee_site].reshape(3, 3)
            T[:3, 3] = d.site_xpos[self._ee_site]
            out.append(T)
        return np.array(out).reshape(-1, 4, 4)

    # ---- rendering -------------------------------------------------------------------------------
    def _get_renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.camera.height, self.camera.width)
            # Free the GL context while the interpreter is still whole (not in a late __del__).
            self._finalizer = weakref.finalize(self, self._renderer.close)
        return self._renderer

    def render(self, depth: bool = True, segmentation: bool = True) -> Frame:
        """Render the head camera: RGB, and optionally metric depth and the object mask."""
        r = self._get_renderer()
        r.update_scene(self.data, camera=self._cam)
        rgb = r.render().copy()
        depth_m = seg = None
        if depth:
            r.enable_depth_rendering()
            r.update_scene(self.data, camera=self._cam)
            depth_m = r.render().astype(np.float32).copy()
            r.disable_depth_rendering()
        if segmentation:
            r.enable_segmentation_rendering()
            r.update_scene(self.data, camera=self._cam)
            ids = r.render()
            r.disable_segmentation_rendering()
            is_geom = ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
            seg = np.where(is_geom, ids[..., 0], -1).astype(np.int32)
        mask = None if seg is None else np.isin(seg, self.object_geom_ids)
        return Frame(rgb=rgb, K=self.K.copy(), T_world_cam=self.T_world_cam, depth=depth_m, object_mask=mask,
                     geom_ids=seg, time=self.time)

    def close(self) -> None:
        if self._renderer is not None:
            self._finalizer()
            self._renderer = None

    def __enter__(self) -> "SimWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
