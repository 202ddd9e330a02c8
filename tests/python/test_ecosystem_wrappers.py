"""Third-party tools on fowm envs, each with its own package installed test-only (tests/python/
packages.py): gymnasium's RecordVideo (moviepy), ResizeObservation (OpenCV), HumanRendering
(pygame), and stable-baselines3 through `fowm.sb3`."""

from __future__ import annotations


import gymnasium as gym
import numpy as np
import pytest

import fowm
from packages import install

MOVIEPY = ["moviepy==2.2.1", "decorator==5.3.2", "imageio==2.38.2", "imageio-ffmpeg==0.8.2", "proglog==0.1.12",
           "tqdm==4.70.1", "python-dotenv==1.2.4", "pillow==11.3.0"]


def make(server, env_id, **kwargs):
    return gym.make(env_id, connect=server.endpoint, namespace=server.namespace, **kwargs)


def test_record_video_writes_an_mp4_of_each_episode(server, tmp_path):
    install("moviepy-2.2.1", MOVIEPY)
    import imageio.v2 as imageio

    env = gym.wrappers.RecordVideo(make(server, "fowm/XarmReach-v0", render_mode="rgb_array", render_size=64),
                                   str(tmp_path / "videos"), episode_trigger=lambda episode: True, disable_logger=True)
    try:
        for episode in range(2):
            env.reset(seed=episode)
            truncated = terminated = False
            while not (terminated or truncated):
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
    finally:
        env.close()
    videos = sorted((tmp_path / "videos").glob("*.mp4"))
    assert [v.name for v in videos] == ["rl-video-episode-0.mp4", "rl-video-episode-1.mp4"]
    reader = imageio.get_reader(str(videos[0]), "ffmpeg")
    frames = [frame for frame in reader]
    reader.close()
    assert len(frames) == 51 and frames[0].shape == (64, 64, 3)  # the reset frame and 50 steps
    assert not np.array_equal(frames[0], frames[-1])


def test_resize_observation_resizes_channels_last_images(server):
    install("opencv-4.12.0.88", ["opencv-python-headless==4.12.0.88"])
    env = gym.wrappers.ResizeObservation(make(server, "fowm/XarmPush-v0", obs="rgb", image_size=64, channels_last=True),
                                         (32, 32))
    try:
        assert env.observation_space.shape == (32, 32, 3)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (32, 32, 3) and obs.dtype == np.uint8 and obs.std() > 0
        obs, *_ = env.step(env.action_space.sample())
        assert obs.shape == (32, 32, 3)
    finally:
        env.close()
    # The default layout is the agent's (3×H×W); channels_last transposes, it does not change pixels.
    first = fowm.make("xarm/push", obs="rgb", image_size=16, connect=server.endpoint, namespace=server.namespace)
    last = fowm.make("xarm/push", obs="rgb", image_size=16, channels_last=True, connect=server.endpoint,
                     namespace=server.namespace)
    try:
        np.testing.assert_array_equal(np.moveaxis(first.reset(seed=3)[0], 0, -1), last.reset(seed=3)[0])
    finally:
        first.close()
        last.close()


def test_human_render_mode_shows_frames_in_a_pygame_window(server, monkeypatch):
    install("pygame-2.6.1", ["pygame==2.6.1"])
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # no display here: pygame's offscreen driver
    monkeypatch.setenv("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    env = make(server, "fowm/XarmReach-v0", render_mode="human", render_size=48)
    try:
        assert env.render_mode == "human"
        env.reset(seed=0)
        env.step(env.action_space.sample())
        import pygame

        surface = pygame.display.get_surface()
        assert surface is not None and surface.get_size() == (48, 48)
        assert pygame.surfarray.array3d(surface).std() > 0
    finally:
        env.close()


@pytest.fixture
def sb3():
    install("stable-baselines3-2.9.2", ["stable-baselines3==2.9.2"])
    import stable_baselines3

    return stable_baselines3


def test_the_sb3_vec_env_follows_sb3_conventions_in_one_batch_per_step(server, sb3):
    from fowm.sb3 import make_sb3_vec

    envs = make_sb3_vec("xarm/reach", 3, action_repeat=25, connect=server.endpoint, namespace=server.namespace)
    try:
        batches = []
        inner = envs.envs._client.batch
        envs.envs._client.batch = lambda *a, **k: batches.append(1) or inner(*a, **k)
        envs.seed(7)
        obs = envs.reset()
        assert obs.shape == (3, 14)
        direct = fowm.make("xarm/reach", connect=server.endpoint, namespace=server.namespace)
        np.testing.assert_array_equal(obs[1], direct.reset(seed=8)[0])  # sub-env i gets seed + i
        direct.close()
        batches.clear()
        obs, rewards, dones, infos = envs.step(np.zeros((3, 3), np.float32))
        assert not dones.any() and rewards.dtype == np.float32 and len(infos) == 3
        obs, rewards, dones, infos = envs.step(np.zeros((3, 3), np.float32))
        assert dones.all(), "two steps of 25 end the 50-step episodes"
        for i in range(3):
            assert infos[i]["TimeLimit.truncated"] is True
            assert infos[i]["terminal_observation"].shape == (14,)
            assert not np.array_equal(infos[i]["terminal_observation"], obs[i]), "obs is the reset's"
            assert "is_success" in infos[i]
        assert batches == [1, 1], "one round trip per step, the ending one included"
    finally:
        envs.close()


def test_sb3_learns_on_fowm_envs(server, sb3):
    from stable_baselines3.common.vec_env import VecMonitor

    from fowm.sb3 import make_sb3_vec

    envs = VecMonitor(make_sb3_vec("xarm/reach", 2, connect=server.endpoint, namespace=server.namespace))
    try:
        model = sb3.SAC("MlpPolicy", envs, learning_starts=50, batch_size=32, train_freq=1, gradient_steps=1,
                        policy_kwargs={"net_arch": [32, 32]}, seed=0, device="cpu")
        model.learn(total_timesteps=200)
        assert model.num_timesteps == 200 and model._n_updates > 0
        assert len(envs.episode_returns) == 0 or np.isfinite(envs.episode_returns).all()
        action, _ = model.predict(envs.reset(), deterministic=True)
        assert action.shape == (2, 3)
    finally:
        envs.close()
