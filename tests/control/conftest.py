"""Session fixtures for the control tests: one tiny configuration (16x16 frames, K = 3), its
environment, and one jitted env step shared by every test."""

import jax
import pytest

from contactjax.config import Config, DataConfig, RenderConfig, TaskConfig
from contactjax.control import env as envlib
from contactjax.control import tasks

CFG = Config(data=DataConfig(K=3, H=4, stride=1, n_frames=40),
             render=RenderConfig(width=16, height=16, chunk=64))


@pytest.fixture(scope="session")
def cfg():
    return CFG


@pytest.fixture(scope="session")
def env(cfg):
    return envlib.make_env(cfg)


@pytest.fixture(scope="session")
def step_jit():
    return jax.jit(envlib.step)


@pytest.fixture(scope="session")
def push_task():
    return TaskConfig(name="push", episodes=3, goal_frames=24, candidates=2, seed=5)


@pytest.fixture(scope="session")
def push_episodes(env, push_task):
    return tasks.evaluation_set(env, push_task)
