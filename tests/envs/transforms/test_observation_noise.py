"""ObservationNoise: Gaussian moments, uniform integer pixel noise, clipping, env and replay buffer."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from manipagents.envs.transforms import ObservationNoise
from tests.envs.transforms.toy_env import EEF, IMAGE, ToyEnv


def check_gaussian(noise: torch.Tensor, std: float) -> None:
    n = noise.numel()
    noise = noise.double().flatten()
    assert abs(noise.mean().item()) < 4 * std / n**0.5
    # sd of the sample sd is about std / sqrt(2n); kurtosis 3 checks the shape
    assert abs(noise.std().item() - std) < 4 * std / (2 * n) ** 0.5
    kurtosis = ((noise / std) ** 4).mean().item()
    assert abs(kurtosis - 3) < 4 * (96 / n) ** 0.5


def check_uniform_integers(noise: torch.Tensor, k: int) -> None:
    assert noise.min() == -k and noise.max() == k
    counts = torch.bincount((noise + k).flatten(), minlength=2 * k + 1).double()
    n, q = counts.sum(), 1 / (2 * k + 1)
    assert torch.all((counts - n * q).abs() < 4 * (n * q * (1 - q)) ** 0.5), counts


def test_env_noise_on_proprioception_and_pixels_including_the_reset_observation():
    base = ToyEnv(horizon=1000, image_size=12)
    env = TransformedEnv(
        ToyEnv(horizon=1000, image_size=12), ObservationNoise([EEF], 0.01, [IMAGE], 5, seed=0)
    )
    base.set_seed(3)
    env.set_seed(3)
    clean, noisy = base.rollout(300), env.rollout(300)
    # values within 5 of 0 or 255 may be clipped (channels 0-1 are 0..11, channel 2 is t)
    pixel_noise = noisy[IMAGE].long() - clean[IMAGE].long()
    unclipped = (clean[IMAGE] >= 5) & (clean[IMAGE] <= 250)
    check_uniform_integers(pixel_noise[unclipped], 5)
    check_gaussian(noisy[("next", *EEF)] - clean[("next", *EEF)], 0.01)
    assert (noisy[EEF][0] != clean[EEF][0]).all()  # reset observation
    assert noisy[IMAGE].dtype == torch.uint8
    check_env_specs(env)


def test_pixels_are_clipped_to_0_255_without_wrapping():
    noise = ObservationNoise(pixel_keys=[IMAGE], pixel_noise=5, seed=0)
    images = torch.zeros(4000, 2, 2, 3, dtype=torch.uint8)
    images[:, 1] = 255
    out = noise(TensorDict({IMAGE: images}, batch_size=[4000]))[IMAGE].long()
    dark, bright = out[:, 0], out[:, 1]
    assert dark.max() == 5 and bright.min() == 250
    # P(clipped to the bound) = 6 / 11 on each side
    for hits in ((dark == 0), (bright == 255)):
        n, q = hits.numel(), 6 / 11
        assert abs(hits.sum().item() - n * q) < 4 * (n * q * (1 - q)) ** 0.5


def test_replay_buffer_batches_get_fresh_noise_per_element():
    noise = ObservationNoise([EEF], std=0.05, seed=1)
    batch = TensorDict({EEF: torch.ones(100, 10, 3)}, batch_size=[100, 10])
    out = noise(batch)[EEF]
    check_gaussian(out - 1, 0.05)
    assert (batch[EEF] == 1).all()  # the input (e.g. a replay buffer's storage) stays clean
    assert torch.equal(ObservationNoise([EEF], std=0.05, seed=1)(batch.clone())[EEF], out)


def test_sub_envs_get_different_noise():
    env = TransformedEnv(SerialEnv(2, lambda: ToyEnv(horizon=4)), ObservationNoise([EEF], 0.01))
    env.set_seed(0)
    rollout = env.rollout(12, break_when_any_done=False)
    residual = rollout[("next", *EEF)] - rollout[("next", *EEF)].round()
    assert not torch.allclose(residual[0], residual[1])
    check_env_specs(env)


def test_bad_keys_and_dtypes_are_rejected():
    with pytest.raises(ValueError, match="at least one"):
        ObservationNoise()
    with pytest.raises(KeyError, match="joint_pos"):
        _ = TransformedEnv(ToyEnv(), ObservationNoise([("observation", "joint_pos")])).observation_spec
    with pytest.raises(TypeError, match="uint8"):
        ObservationNoise(pixel_keys=[EEF])(TensorDict({EEF: torch.zeros(3)}, []))
    with pytest.raises(TypeError, match="floating"):
        ObservationNoise([IMAGE])(TensorDict({IMAGE: torch.zeros(2, 2, 3, dtype=torch.uint8)}, []))
