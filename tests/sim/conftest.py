"""Session fixtures for the sim tests: ONE compiled rollout program (N=16, T=40, default config)
shared by every test, with sampled and hand-crafted trajectories."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax.config import SimConfig
from contactjax.sim import rollout as ro
from contactjax.sim.scene import build_scene

N, T = 16, 40
# rows of the crafted batch
FALL, UNTOUCHED, PENDULUM, OFF_TABLE, BLOWUP = 0, 1, 2, 3, 4


@pytest.fixture(scope="session")
def cfg():
    return SimConfig()


@pytest.fixture(scope="session")
def scene(cfg):
    return build_scene(cfg)


@pytest.fixture(scope="session")
def params(cfg):
    return ro.sample_batch(jax.random.key(0), cfg, N, T)


@pytest.fixture(scope="session")
def traj(cfg, params):
    return jax.block_until_ready(ro.rollout(cfg, params, T))


def _quiet(params, row):
    """Zero controls for `row`."""
    plan = params.plan
    plan = plan._replace(scripted=plan.scripted.at[row].set(False),
                         ou=plan.ou.at[row].set(0.0))
    return params._replace(plan=plan)


@pytest.fixture(scope="session")
def crafted_params(scene, params):
    p = params
    qa = int(scene.object_qpos_adr[0])
    px, py, pz, pyaw = (int(a) for a in scene.pusher_qpos_adr)
    fq = int(scene.finger_qpos_adr)
    q = p.qpos0
    small = jnp.array([0.03, 0.03, 0.03])

    def place(q, row, obj_xyz, pusher_xy, finger=0.0):
        q = q.at[row, qa:qa + 3].set(jnp.asarray(obj_xyz))
        q = q.at[row, qa + 3:qa + 7].set(jnp.array([1.0, 0, 0, 0]))
        q = q.at[row, px].set(pusher_xy[0]).at[row, py].set(pusher_xy[1])
        return q.at[row, pz].set(0.0).at[row, pyaw].set(0.0).at[row, fq].set(finger)

    size = p.obj_size
    for row in (FALL, UNTOUCHED, PENDULUM, OFF_TABLE, BLOWUP):
        p = _quiet(p, row)
        size = size.at[row, 0].set(small)
    p = p._replace(obj_size=size)
    q = place(q, FALL, (0.06, 0.06, 0.5), (-0.2, -0.2))
    q = place(q, UNTOUCHED, (0.08, 0.08, 0.03), (-0.15, -0.15))
    q = place(q, PENDULUM, (0.08, 0.08, 0.03), (0.0, 0.0), finger=0.6)
    q = place(q, OFF_TABLE, (0.5, 0.0, 0.03), (-0.15, 0.0))
    q = place(q, BLOWUP, (0.08, 0.08, 0.03), (-0.15, 0.0))
    qvel = p.qvel0.at[BLOWUP, int(scene.object_dof_adr[0]) + 2].set(500.0)
    # keep inertia consistent with the new size
    inertia = p.obj_inertia
    for row in (FALL, UNTOUCHED, PENDULUM, OFF_TABLE, BLOWUP):
        m = p.obj_mass[row, 0]
        inertia = inertia.at[row, 0].set(jnp.full(3, m / 3.0 * 2 * 0.03 ** 2))
    return p._replace(qpos0=q, qvel0=qvel, obj_inertia=inertia)


@pytest.fixture(scope="session")
def crafted(cfg, crafted_params):
    return jax.block_until_ready(ro.rollout(cfg, crafted_params, T))


def np_tree(x):
    return jax.tree.map(np.asarray, x)
