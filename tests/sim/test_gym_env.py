"""``hilobc/Drive-v0`` as a user of Gymnasium and Stable-Baselines3 sees it (issue "open"): both
env checkers pass, a random rollout goes through ``RecordEpisodeStatistics``, PPO trains a few
hundred steps on the state-only variant, the reward adds up to the scorer's figures, and the
episode ends as the scorer says. Only the public Gymnasium API is used, plus ``import
sim.envs``."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim.envs  # noqa: F401  (registers hilobc/Drive-v0)

pytestmark = pytest.mark.process  # PPO and several hundred simulated steps


def test_gymnasium_checker_passes_with_cameras_and_render():
    env = gymnasium.make("hilobc/Drive-v0", route="tiny-00", seed=0, cameras=True,
                         render_mode="rgb_array")  # fmt: skip
    check_env(env.unwrapped)
    obs, info = env.reset(seed=3)
    assert set(obs) == {"left", "middle", "right", "motion", "motion_history", "targets",
                        "instruction"}  # fmt: skip
    assert obs["middle"].shape == (144, 256, 3) and obs["middle"].dtype == np.uint8
    assert isinstance(obs["instruction"], str) and obs["instruction"]
    assert info["rc"] == 0.0 and info["ds"] == 0.0 and info["route"] == "tiny-00"
    frame = env.render()
    assert frame.shape == (144 + 400, 3 * 256, 3) and frame.dtype == np.uint8
    # The tile's top row is the three views, in order (RGB, as the observation).
    assert np.array_equal(frame[:144, 256:512], obs["middle"])
    env.close()


def test_stable_baselines3_checker_passes_with_cameras():
    """SB3 has no ``Text`` space, so its checker gets the instruction as a command id; the
    views are channel-last uint8 images, which SB3 accepts as they are."""
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = gymnasium.make("hilobc/Drive-v0", route="tiny-00", seed=0, cameras=True,
                         instruction="id", render_mode="rgb_array")  # fmt: skip
    sb3_check(env.unwrapped)
    env.close()


def test_stable_baselines3_checker_and_ppo_on_the_state_only_variant():
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = gymnasium.make("hilobc/Drive-v0", route="tiny-01", cameras=False, instruction="id",
                         max_steps=200)  # fmt: skip
    sb3_check(env.unwrapped)
    model = PPO("MultiInputPolicy", env, n_steps=128, batch_size=64, n_epochs=2, seed=0,
                device="cpu", verbose=0)  # fmt: skip
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action.astype(np.float32))


def test_random_rollout_statistics_and_the_reward_adds_up():
    env = gymnasium.wrappers.RecordEpisodeStatistics(
        gymnasium.make("hilobc/Drive-v0", route="tiny-02", seed=1, cameras=False, max_steps=150)
    )
    env.action_space.seed(0)
    obs, info = env.reset(seed=1)
    total, steps, costs = 0.0, 0, 0.0
    while True:
        obs, r, terminated, truncated, info = env.step(env.action_space.sample())
        total += r
        steps += 1
        costs += sum({"collision_vehicle": 0.4, "collision_layout": 0.35, "red_light": 0.3}
                     .get(i["type"], 0.0) for i in info["infractions"])  # fmt: skip
        if terminated or truncated:
            break
    assert truncated and not terminated and steps == 150
    stats = info["episode"]
    assert stats["l"] == 150 and stats["r"] == pytest.approx(total, abs=1e-4)
    # Progress minus infractions: the rewards sum to RC / 100 less the infractions' costs.
    assert total == pytest.approx(info["rc"] / 100.0 - costs, abs=1e-6)
    assert 0.0 <= info["ds"] <= info["rc"] <= 100.0


def test_a_car_that_never_moves_is_terminated_as_blocked():
    env = gymnasium.make("hilobc/Drive-v0", route="tiny-03", cameras=False)
    env.reset(seed=0)
    steps = 0
    while True:
        _, _, terminated, truncated, info = env.step(np.array([0.0, 0.0, 1.0], np.float32))
        steps += 1
        if terminated or truncated:
            break
    assert terminated and not truncated and info["failure"] == "agent_blocked"
    # 60 s below 0.1 m/s, counted once the car has braked to a stop (about 1.6 s here).
    assert 60.0 <= info["time"] <= 65.0 and steps == pytest.approx(15 * info["time"], abs=2)
    assert info["rc"] < 10.0  # the metres it rolled while braking


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="render_mode"):
        sim.envs.DriveEnv(render_mode="human")
    with pytest.raises(ValueError, match="instruction"):
        sim.envs.DriveEnv(instruction="tokens")
    with pytest.raises(KeyError):
        sim.envs.DriveEnv(route="nowhere-00")


def test_the_env_is_registered_by_its_module_only():
    """Importing the rest of the project (the CLI, the server, the workflow, the trainer)
    registers nothing with Gymnasium; ``import sim.envs`` does (a fresh interpreter)."""
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import gymnasium\n"
        "import sim, sim.hil.evaluate, hilobc.cli, server.app, workflow.rounds, trainer.agent\n"
        "assert 'hilobc/Drive-v0' not in gymnasium.registry, 'registered without sim.envs'\n"
        "import sim.envs\n"
        "assert 'hilobc/Drive-v0' in gymnasium.registry\n"
        "print('ok')\n"
    )
    root = Path(__file__).resolve().parents[2]
    p = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True,
                       timeout=300)  # fmt: skip
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr[-2000:]
