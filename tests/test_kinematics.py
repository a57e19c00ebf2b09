"""Arm kinematics from MJCF and inverse kinematics, against MuJoCo C and pytorch-kinematics.

Compiles dominate this file's run time, so the IK tests share three jitted calls (module fixtures):
the Panda on many random targets plus bad ones, the Panda's forward-mode derivative, and a second
arm's reverse-mode derivative.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import pytorch_kinematics as pk
import pytorch_kinematics.mjcf  # makes pk.mjcf available
import torch
from scipy.spatial.transform import Rotation

from jaxreorient import geometry
from jaxreorient.kinematics import Arm, IKConfig, IKResult, IKStatus
from sim import arm as sim_arm

# float64: these tests compare against MuJoCo C's float64 kinematics and finite differences of float64 IK.
pytestmark = pytest.mark.float64

# The acceptance test is >= 99.5% success at 1 mm / 0.5 deg on 10,000 targets; that takes
# about a minute on a 2-core CPU, so the suite runs 2,000 and scripts/bench_ik.py runs 10,000.
N_IK_TARGETS = 2_000

# A 6-DoF arm unlike the Panda: degrees, a slide joint, frames given by euler, axisangle, xyaxes,
# zaxis and quat, unnormalised and negative joint axes, a base that is not the root and sits on
# a moving body. {lift}/{pitch}/{roll}: extra joint attributes (MuJoCo joint pos/ref), {box}: a free
# body elsewhere in the model; pytorch-kinematics models neither, so only ARM6_XML goes to it.
ARM6_TEMPLATE = """
<mujoco model="arm6">
  <compiler angle="degree" eulerseq="zyx" autolimits="true"/>
  <default><geom type="sphere" size="0.03" contype="0" conaffinity="0"/></default>
  <worldbody>
    {box}
    <body name="mount" pos="0.4 -0.2 0.3" euler="30 0 10">
      <joint name="rail" type="slide" axis="1 0 0" range="-1 1"/>
      <geom/>
      <body name="base" pos="0 0 0.05" axisangle="0 0 1 20">
        <body name="column" pos="0 0 0.1">
          <joint name="lift" type="slide" axis="0 0 1" range="-0.2 0.3" {lift}/>
          <geom/>
          <body name="shoulder" pos="0 0 0.2" euler="45 0 0">
            <joint name="yaw" axis="0 0 1" range="-170 170"/>
            <geom/>
            <body name="upper" pos="0.05 0 0.1" xyaxes="1 0 0 0 0 1">
              <joint name="pitch" axis="0 0 1" range="-100 100" {pitch}/>
              <geom/>
              <body name="fore" pos="0.4 0 0" zaxis="0 1 0">
                <joint name="elbow" axis="0 0 -2" range="-150 150"/>
                <geom/>
                <body name="wrist" pos="0.05 0.35 0" quat="0.5 0.5 0.5 0.5">
                  <joint name="roll" axis="1 1 0" range="-180 180" {roll}/>
                  <geom/>
                  <body name="hand" pos="0.05 0 0.05" euler="0 90 0">
                    <joint name="bend" axis="0 1 0" range="-120 120"/>
                    <geom/>
                    <site name="tool" pos="0.02 0.03 0.12" euler="10 20 30"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="sensor" pos="0 1 0"><geom/><site name="lidar"/></body>
  </worldbody>
</mujoco>
"""
ARM6_XML = ARM6_TEMPLATE.format(lift="", pitch="", roll="", box="")
ARM6_OFFSETS_XML = ARM6_TEMPLATE.format(lift='ref="0.05"', pitch='pos="0.02 0.01 -0.03" ref="10"',
                                        roll='pos="0 0.04 0.01"',
                                        box='<body name="box" pos="1 1 0.1"><freejoint/><geom/></body>')
ARM6_JOINTS = ("lift", "yaw", "pitch", "elbow", "roll", "bend")

# name -> (xml, base body, site, compare with pytorch-kinematics)
ARMS = {
    "panda": (sim_arm.arm_mjcf(), sim_arm.BASE_BODY, sim_arm.EE_SITE, True),
    "arm6": (ARM6_XML, "base", "tool", True),
    "arm6_offsets": (ARM6_OFFSETS_XML, "base", "tool", False),
}


@pytest.fixture(scope="module")
def arms() -> dict[str, Arm]:
    return {name: Arm.from_mjcf(xml, base, site) for name, (xml, base, site, _) in ARMS.items()}


def random_q(arm: Arm, rng: np.random.Generator, shape=()) -> np.ndarray:
    lim = np.asarray(arm.q_limits)
    return rng.uniform(lim[:, 0], lim[:, 1], size=(*shape, arm.num_joints))


# ----------------------------------------------------------------------------- references


def mujoco_reference(xml: str, base: str, site: str, joint_names, q: np.ndarray, rng):
    """T_base_site (k, 4, 4) and J (k, 6, n) in the base frame from MuJoCo C, for q (k, n).
    Joints off the chain (a moving base, a free body) get random values: they must not matter."""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    qadr = [m.jnt_qposadr[m.joint(j).id] for j in joint_names]
    dadr = [m.jnt_dofadr[m.joint(j).id] for j in joint_names]
    bid, sid = m.body(base).id, m.site(site).id
    Ts, Js = [], []
    for qk in q:
        d.qpos[:] = m.qpos0
        d.qpos[:] += 0.1 * rng.standard_normal(m.nq)
        d.qpos[qadr] = qk
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)  # mj_jacSite needs cdof
        R_wb, p_wb = d.xmat[bid].reshape(3, 3), d.xpos[bid]
        T = np.eye(4)
        T[:3, :3] = R_wb.T @ d.site_xmat[sid].reshape(3, 3)
        T[:3, 3] = R_wb.T @ (d.site_xpos[sid] - p_wb)
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jacp, jacr, sid)
        Ts.append(T)
        Js.append(np.vstack([R_wb.T @ jacp[:, dadr], R_wb.T @ jacr[:, dadr]]))
    return np.array(Ts), np.array(Js)


def pk_chain(xml: str, base: str, site: str):
    # pytorch-kinematics 0.10 looks MuJoCo's numpy-int joint types up in a dict keyed by MuJoCo
    # enums, which MuJoCo 4 no longer matches (KeyError): key the same mapping by numpy ints.
    pk.mjcf.JOINT_TYPE_MAP = {np.int32(int(k)): v for k, v in pk.mjcf.JOINT_TYPE_MAP.items()}
    return pk.build_serial_chain_from_mjcf(xml, site, base).to(dtype=torch.float64)


def pk_reference(xml: str, base: str, site: str, q: np.ndarray):
    chain = pk_chain(xml, base, site)
    qt = torch.as_tensor(q, dtype=torch.float64)
    T = chain.forward_kinematics(qt).get_matrix().numpy()
    J = chain.jacobian(qt).numpy()
    return T, J, tuple(chain.get_joint_parameter_names())


# ----------------------------------------------------------------------------- construction


def test_from_mjcf_reads_names_limits_and_types(arms):
    panda = arms["panda"]
    assert panda.joint_names == tuple(sim_arm.joint_names())
    np.testing.assert_allclose(panda.q_limits, sim_arm.PANDA_LIMITS)
    assert not np.any(panda.is_slide)
    arm6 = arms["arm6"]
    assert arm6.joint_names == ARM6_JOINTS
    np.testing.assert_array_equal(arm6.is_slide, [True, False, False, False, False, False])
    np.testing.assert_allclose(arm6.q_limits[0], [-0.2, 0.3])
    np.testing.assert_allclose(arm6.q_limits[1], np.deg2rad([-170, 170]))
    # The Arm is a pytree of arrays with its names static.
    leaves, treedef = jax.tree.flatten(panda)
    assert all(isinstance(x, jax.Array) for x in leaves)
    assert jax.tree.unflatten(treedef, leaves).joint_names == panda.joint_names


def test_from_mjcf_accepts_path_and_model(tmp_path, arms):
    path = tmp_path / "arm6.xml"
    path.write_text(ARM6_XML)
    for source in (path, str(path), mujoco.MjModel.from_xml_string(ARM6_XML)):
        arm = Arm.from_mjcf(source, "base", "tool")
        for a, b in zip(jax.tree.leaves(arm), jax.tree.leaves(arms["arm6"])):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    ("xml", "base", "site", "message"),
    [
        (ARM6_XML, "nope", "tool", "base_body 'nope'"),
        (ARM6_XML, "base", "nope", "ee_site 'nope'"),
        (ARM6_XML, "sensor", "tool", "not an ancestor"),
        (ARM6_XML, "hand", "tool", "no joints"),
        (ARM6_XML.replace('name="roll" axis="1 1 0" range="-180 180"', 'name="roll" type="ball"'),
         "base", "tool", "joint 'roll'.*ball"),
        ("<mujoco><worldbody><body name='a'><geom size='1'/></worldbody></mujoco>", "a", "s", "compile|XML|Error"),
        ("/no/such/arm.xml", "base", "tool", "does not exist"),
    ],
)
def test_from_mjcf_rejects_bad_models(xml, base, site, message):
    with pytest.raises(ValueError, match=message):
        Arm.from_mjcf(xml, base, site)


def test_from_mjcf_allows_a_free_joint_off_the_chain():
    # "box" has a free joint and "mount" a slide above the base: neither is on base -> tool.
    arm = Arm.from_mjcf(ARM6_OFFSETS_XML, "base", "tool")
    assert arm.joint_names == ARM6_JOINTS
    # From the world, the mount's slide joins the chain.
    assert Arm.from_mjcf(ARM6_OFFSETS_XML, "world", "tool").joint_names == ("rail", *ARM6_JOINTS)


# ----------------------------------------------------------------------------- fk and jacobian


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("batch", [(), (1,), (3, 2)])
@pytest.mark.parametrize("name", list(ARMS))
def test_fk_and_jacobian_match_mujoco_and_pytorch_kinematics(arms, name, batch, seed):
    xml, base, site, with_pk = ARMS[name]
    arm = arms[name]
    rng = np.random.default_rng(seed)
    q = random_q(arm, rng, batch)
    T = np.asarray(arm.fk(q))
    J = np.asarray(arm.jacobian(q))
    assert T.shape == (*batch, 4, 4) and J.shape == (*batch, 6, arm.num_joints)
    q_flat = q.reshape(-1, arm.num_joints)
    T_mj, J_mj = mujoco_reference(xml, base, site, arm.joint_names, q_flat, rng)
    np.testing.assert_allclose(T.reshape(-1, 4, 4), T_mj, atol=1e-6)
    np.testing.assert_allclose(J.reshape(-1, 6, arm.num_joints), J_mj, atol=1e-6)
    if with_pk:
        T_pk, J_pk, names_pk = pk_reference(xml, base, site, q_flat)
        assert names_pk == arm.joint_names
        np.testing.assert_allclose(T.reshape(-1, 4, 4), T_pk, atol=1e-6)
        np.testing.assert_allclose(J.reshape(-1, 6, arm.num_joints), J_pk, atol=1e-6)


def test_fk_and_jacobian_reject_wrong_shapes(arms):
    arm = arms["panda"]
    for bad in (np.zeros(6), np.zeros((2, 8)), np.float64(0.0)):
        with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 7\)"):
            arm.fk(bad)
        with pytest.raises(ValueError, match=r"q must have shape"):
            arm.jacobian(bad)


# ----------------------------------------------------------------------------- inverse kinematics


def bad_targets(T_reach: np.ndarray) -> dict[str, np.ndarray]:
    """Targets the Panda cannot reach (its reach from the shoulder is about 1 m)."""
    T0 = T_reach[0]
    out = {}
    out["far"] = T0.copy()
    out["far"][:3, 3] = [2.0, 0.5, 0.3]
    out["behind_below_base"] = T0.copy()
    out["behind_below_base"][:3, 3] = [-0.6, 0.0, -0.9]
    return out


def non_poses(T0: np.ndarray) -> dict[str, tuple[np.ndarray, str, IKStatus]]:
    """Targets that are not finite rigid transforms: (target, the ValueError outside jit, the status inside)."""
    out = {}
    T = T0.copy()
    T[0, 3] = np.nan
    out["nan"] = (T, "T_base_target contains NaN or inf", IKStatus.NON_FINITE_TARGET)
    T = T0.copy()
    T[1, 1] = np.nan
    out["nan_rotation"] = (T, "T_base_target contains NaN or inf", IKStatus.NON_FINITE_TARGET)
    T = T0.copy()
    T[2, 3] = np.inf
    out["inf"] = (T, "T_base_target contains NaN or inf", IKStatus.NON_FINITE_TARGET)
    T = T0.copy()
    T[:3, :3] *= 1.5
    out["scaled"] = (T, "T_base_target[..., :3, :3] is not a rotation matrix (|R^T R - I| = 1.25e+00, det 3.38; "
                        "a rotation has |R^T R - I| <= 1e-05 and det +1)", IKStatus.NOT_RIGID_TARGET)
    T = T0.copy()
    T[:3, 0] *= -1.0
    out["reflection"] = (T, "T_base_target[..., :3, :3] is not a rotation matrix (|R^T R - I| = 0.00e+00, det -1; "
                            "a rotation has |R^T R - I| <= 1e-05 and det +1)", IKStatus.NOT_RIGID_TARGET)
    T = T0.copy()
    T[3, 0] = 0.5
    out["last_row"] = (T, "T_base_target is not rigid: its last row is [0.5, 0.0, 0.0, 1.0], expected [0, 0, 0, 1]",
                       IKStatus.NOT_RIGID_TARGET)
    return out


@pytest.fixture(scope="module")
def panda_ik(arms):
    """One jitted call: N_IK_TARGETS reachable targets (FK of random in-limit q) + bad targets."""
    arm = arms["panda"]
    rng = np.random.default_rng(1234)
    q_true = random_q(arm, rng, (N_IK_TARGETS,))
    T_reach = np.asarray(arm.fk(q_true))
    bad = bad_targets(T_reach)
    T_all = np.concatenate([T_reach, np.stack(list(bad.values()))])
    result = arm.ik(T_all, jax.random.key(0))
    result = jax.tree.map(np.asarray, result)
    return T_all, result, {name: N_IK_TARGETS + i for i, name in enumerate(bad)}


def assert_inside_limits(arm: Arm, q: np.ndarray):
    lim = np.asarray(arm.q_limits)
    assert np.all(q >= lim[:, 0]) and np.all(q <= lim[:, 1])


def test_ik_panda_solves_random_reachable_targets(arms, panda_ik):
    arm = arms["panda"]
    T_all, result, _ = panda_ik
    assert isinstance(result, IKResult)
    n = N_IK_TARGETS
    ok = result.ok[:n]
    assert ok.mean() >= 0.995, f"IK success {ok.mean():.4f} on {n} targets"
    assert_inside_limits(arm, result.q)
    # The reported errors are the true errors of the returned q, and ok is exactly the criterion.
    T_q = np.asarray(arm.fk(result.q[:n]))
    pos_err = np.linalg.norm(T_q[:, :3, 3] - T_all[:n, :3, 3], axis=-1)
    rot_err = np.asarray(geometry.geodesic_angle(T_q[:, :3, :3], T_all[:n, :3, :3]))
    np.testing.assert_allclose(result.pos_err[:n], pos_err, atol=1e-9)
    np.testing.assert_allclose(result.rot_err[:n], rot_err, atol=1e-7)
    np.testing.assert_array_equal(ok, (pos_err <= 1e-3) & (rot_err <= np.deg2rad(0.5)))
    # Converged seeds are polished far below the tolerance (unless max_iters ends the polish).
    assert np.median(result.pos_err[:n][ok]) < 1e-7


@pytest.mark.parametrize("name", ["far", "behind_below_base"])
def test_ik_bad_targets_fail_cleanly(arms, panda_ik, name):
    _, result, index = panda_ik
    i = index[name]
    assert not result.ok[i] and result.status[i] == IKStatus.NOT_REACHED
    for field in (result.q[i], result.pos_err[i], result.rot_err[i]):
        assert np.all(np.isfinite(field))
    assert result.pos_err[i] > 1e-3  # the nearest miss's true error, not 0
    assert_inside_limits(arms["panda"], result.q[i])


def test_ik_reachable_targets_have_status_ok(panda_ik):
    _, result, _ = panda_ik
    np.testing.assert_array_equal(result.status[:N_IK_TARGETS] == IKStatus.OK, result.ok[:N_IK_TARGETS])


@pytest.mark.parametrize("name", ["nan", "nan_rotation", "inf", "scaled", "reflection", "last_row"])
def test_ik_refuses_non_poses_outside_jit(arms, name):
    arm = arms["panda"]
    T0 = np.array([[0.0, -1.0, 0.0, 0.4], [1.0, 0.0, 0.0, 0.1], [0.0, 0.0, 1.0, 0.5], [0.0, 0.0, 0.0, 1.0]])
    T, message, _ = non_poses(T0)[name]
    with pytest.raises(ValueError) as info:
        arm.ik(T, jax.random.key(0))
    assert str(info.value) == message
    # In a batch the message names the entry.
    with pytest.raises(ValueError) as info:
        arm.ik(np.stack([T0, T0, T]), jax.random.key(0))
    if "NaN" in message:
        assert str(info.value) == message + " at index 2"
    else:
        assert " at [2]" in str(info.value)


def test_ik_reports_non_poses_as_a_status_inside_jit(arms):
    """Traced targets are not validated: a NaN or non-rigid one gets its status, ok False, infinite
    errors (never NaN, never 0), a finite q inside the limits; the good targets of the batch are
    unaffected. In the suite's precision (float32 or float64)."""
    arm = arms["panda"]
    rng = np.random.default_rng(5)
    q_true = random_q(arm, rng, (3,))
    T_good = np.asarray(arm.fk(q_true), np.float64)
    cases = non_poses(T_good[0])
    T_all = np.concatenate([T_good, np.stack([c[0] for c in cases.values()])])
    solve = jax.jit(lambda T: arm.ik(T, jax.random.key(0)))
    res = jax.tree.map(np.asarray, solve(T_all))
    np.testing.assert_array_equal(res.status[3:], [int(c[2]) for c in cases.values()])
    assert not res.ok[3:].any() and np.all(np.isinf(res.pos_err[3:])) and np.all(np.isinf(res.rot_err[3:]))
    assert np.all(np.isfinite(res.q)) and not np.any(np.isnan(res.pos_err)) and not np.any(np.isnan(res.rot_err))
    assert_inside_limits(arm, res.q)
    assert res.ok[:3].all() and np.all(res.status[:3] == IKStatus.OK)
    # The good targets are solved as without the bad ones in the batch (FK of q against the target).
    T_q = np.asarray(arm.fk(res.q[:3]), np.float64)
    tol = 1e-3 if res.q.dtype == np.float32 else 1e-6
    np.testing.assert_allclose(T_q[:, :3, 3], T_good[:, :3, 3], atol=tol)
    # The derivative where the target is not a pose is zero, not NaN.
    g = jax.grad(lambda T: jnp.sum(arm.ik(T, jax.random.key(0)).q))(jnp.asarray(cases["nan"][0]))
    assert np.all(np.asarray(g) == 0.0)


def test_ik_rejects_bad_inputs(arms):
    arm = arms["panda"]
    key = jax.random.key(0)
    T = np.eye(4)
    with pytest.raises(ValueError, match=r"T_base_target must have shape \(\.\.\., 4, 4\)"):
        arm.ik(np.eye(4)[:3], key)
    with pytest.raises(ValueError, match=r"q_init must have shape \(\.\.\., 7\)"):
        arm.ik(T, key, q_init=np.zeros(6))
    with pytest.raises(ValueError, match="does not broadcast"):
        arm.ik(np.stack([T, T]), key, q_init=np.zeros((3, 7)))
    with pytest.raises(ValueError, match="num_seeds"):
        arm.ik(T, key, IKConfig(num_seeds=0))
    with pytest.raises(ValueError, match="pos_tol"):
        arm.ik(T, key, IKConfig(pos_tol=-1.0))
    with pytest.raises(ValueError, match="rot_weight"):
        arm.ik(T, key, IKConfig(rot_weight=float("nan")))


def perturbed(T: np.ndarray, twist: np.ndarray, eps: float) -> np.ndarray:
    """T moved by eps * (dp, dw): position + eps dp, rotation exp(eps [dw]) R (base-frame twist)."""
    out = T.copy()
    out[:3, :3] = Rotation.from_rotvec(eps * twist[3:]).as_matrix() @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + eps * twist[:3]
    return out


def tangent(T: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """d/d eps of :func:`perturbed` at eps = 0."""
    dT = np.zeros((4, 4))
    dT[:3, :3] = np.asarray(geometry.skew(twist[3:])) @ T[:3, :3]
    dT[:3, 3] = twist[:3]
    return dT


EPS = 1e-6


def test_ik_panda_forward_derivative_matches_finite_differences(arms, panda_ik):
    """Redundant arm, warm-started at the solution: dq/dT is the minimum-norm joint motion, and
    the solver restarted at q from a nudged target follows it."""
    arm = arms["panda"]
    T_all, result, _ = panda_ik
    lim = np.asarray(arm.q_limits)
    margin = np.min(np.minimum(result.q - lim[:, 0], lim[:, 1] - result.q), axis=-1)[:N_IK_TARGETS]
    picks = np.flatnonzero(result.ok[:N_IK_TARGETS] & (margin > 1e-2))[:3]
    rng = np.random.default_rng(7)
    twists = rng.standard_normal((len(picks), 6))
    T_c = T_all[picks]
    T_batch = np.stack([T_c, [perturbed(T, w, EPS) for T, w in zip(T_c, twists)],
                        [perturbed(T, w, -EPS) for T, w in zip(T_c, twists)]])  # (3, k, 4, 4)
    dT = np.stack([[tangent(T, w) for T, w in zip(T_c, twists)], np.zeros_like(T_c), np.zeros_like(T_c)])
    q_init = np.broadcast_to(result.q[picks], (3, len(picks), arm.num_joints))

    def solve(T):
        return arm.ik(T, jax.random.key(1), q_init=q_init).q

    q_out, dq = jax.jvp(solve, (jnp.asarray(T_batch),), (jnp.asarray(dT),))
    q_out, dq = np.asarray(q_out), np.asarray(dq)
    np.testing.assert_allclose(q_out[0], result.q[picks], atol=1e-9)  # warm start kept when it solves
    fd = (q_out[1] - q_out[2]) / (2 * EPS)
    np.testing.assert_allclose(dq[0], fd, rtol=1e-3, atol=1e-5)
    assert np.all(np.linalg.norm(dq[0], axis=-1) > 0.1)  # a non-trivial derivative
    # The derivative keeps the end effector on the moving target: J dq = (dp, dw).
    J = np.asarray(arm.jacobian(q_out[0]))
    np.testing.assert_allclose(np.einsum("kij,kj->ki", J, dq[0]), twists, atol=1e-6)
    # Minimum norm: no component in the Jacobian's null space.
    for Jk, dqk in zip(J, dq[0]):
        null = np.linalg.svd(Jk)[2][-1]
        assert abs(null @ dqk) < 1e-6 * np.linalg.norm(dqk)
    assert np.all(dq[1:] == 0)


@pytest.fixture(scope="module")
def arm6_ik(arms):
    """Second arm, one reverse-mode call: random targets, then k centres and their +-EPS nudges."""
    arm = arms["arm6_offsets"]
    rng = np.random.default_rng(99)
    n_rand, k = 500, 3
    T_rand = np.asarray(arm.fk(random_q(arm, rng, (n_rand,))))
    T_c = T_rand[:k]
    twists = rng.standard_normal((k, 6))
    T_plus = np.stack([perturbed(T, w, EPS) for T, w in zip(T_c, twists)])
    T_minus = np.stack([perturbed(T, w, -EPS) for T, w in zip(T_c, twists)])
    T_nan = T_c[:1].copy()
    T_nan[0, 0, 0] = np.nan
    T_all = np.concatenate([T_rand, T_plus, T_minus, T_nan])
    cot = np.zeros((len(T_all), arm.num_joints))
    cot[:k] = rng.standard_normal((k, arm.num_joints))
    cot[-1] = 1.0  # a gradient through a NaN target must come back zero, not NaN

    # A non-redundant arm has a few isolated solutions (not a manifold), so fewer random seeds
    # start in a basin and they take longer: twice the default seeds and iterations.
    config = IKConfig(num_seeds=32, max_iters=32)

    def solve(T):
        result = arm.ik(T, jax.random.key(2), config)
        return result.q, result

    _, vjp, result = jax.vjp(solve, jnp.asarray(T_all), has_aux=True)
    (grad_T,) = vjp(jnp.asarray(cot))
    return {"T": T_all, "grad_T": np.asarray(grad_T), "cot": cot, "twists": twists, "n_rand": n_rand, "k": k,
            "result": jax.tree.map(np.asarray, result)}


def test_ik_second_arm_solves_random_targets(arms, arm6_ik):
    arm = arms["arm6_offsets"]
    result, n = arm6_ik["result"], arm6_ik["n_rand"]
    assert result.ok[:n].mean() >= 0.995, f"IK success {result.ok[:n].mean():.4f} on {n} targets"
    assert_inside_limits(arm, result.q)
    T_q = np.asarray(arm.fk(result.q[:n]))
    np.testing.assert_allclose(result.pos_err[:n], np.linalg.norm(T_q[:, :3, 3] - arm6_ik["T"][:n, :3, 3], axis=-1),
                               atol=1e-9)


def test_ik_second_arm_reverse_derivative_matches_finite_differences(arm6_ik):
    """Non-redundant arm, cold start: the same seeds from a nudged target reach the same branch."""
    k, n = arm6_ik["k"], arm6_ik["n_rand"]
    result, grad_T = arm6_ik["result"], arm6_ik["grad_T"]
    assert np.all(result.ok[:k]) and np.all(result.ok[n:-1])
    fd = (result.q[n:n + k] - result.q[n + k:n + 2 * k]) / (2 * EPS)  # (k, n_joints)
    lhs = np.einsum("kj,kj->k", arm6_ik["cot"][:k], fd)
    dT = np.stack([tangent(T, w) for T, w in zip(arm6_ik["T"][:k], arm6_ik["twists"])])
    rhs = np.einsum("kij,kij->k", grad_T[:k], dT)
    np.testing.assert_allclose(rhs, lhs, rtol=1e-4, atol=1e-5)
    assert np.all(grad_T[k:] == 0) and np.all(np.isfinite(grad_T))
    assert not result.ok[-1] and np.all(np.isfinite(result.q[-1]))  # the NaN target


@pytest.mark.parametrize("seed", [0, 1])
def test_ik_fixed_trip_loop_gives_the_same_solutions(arms, monkeypatch, seed):
    """With ``_jax_setup.FIXED_TRIP_LOOPS`` the LM loop runs a fixed number of iterations, frozen once
    a seed is polished: every field equals the early-stopping loop's, bit for bit, on reachable and
    unreachable targets, with and without a warm start."""
    from jaxreorient import _jax_setup
    from jaxreorient.kinematics import _ik_flat

    arm = arms["panda"]
    rng = np.random.default_rng(300 + seed)
    T_reach = np.asarray(arm.fk(random_q(arm, rng, (12,))))
    dtype = arm.T_joint_ee.dtype  # what Arm.ik casts its targets to
    T_all = np.concatenate([T_reach, np.stack(list(bad_targets(T_reach).values()))]).astype(dtype)
    q_init = random_q(arm, rng, (len(T_all),)).astype(dtype)
    config = IKConfig(num_seeds=4, max_iters=24)
    out = {}
    for fixed in (False, True):
        monkeypatch.setattr(_jax_setup, "FIXED_TRIP_LOOPS", fixed)
        # A new function object, so its trace does not come from the other form's cache.
        solve = jax.jit(lambda *args: _ik_flat.__wrapped__(*args))
        out[fixed] = [jax.tree.map(np.asarray, solve(arm, jnp.asarray(T_all), jax.random.key(seed), qi, config))
                      for qi in (None, jnp.asarray(q_init))]
    for a, b in zip(out[False], out[True]):
        assert a.ok[:12].mean() > 0.5 and not a.ok[12:].any()
        for name in ("q", "ok", "pos_err", "rot_err", "status"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
