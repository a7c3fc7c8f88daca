"""FrameDelay: exact hold periods, reset refresh, random phases, per-sub-env resets."""

import pytest
import torch
from torchrl.envs import Compose, SerialEnv, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs

from manipagents.envs.transforms import FrameDelay, ObservationNoise, RandomCrop
from tests.envs.transforms.toy_env import EEF, IMAGE, ToyEnv

# ToyEnv: image channel 2 and eef[1] are the raw step index t of the episode, eef[2] the episode.


def raw_step_of(data) -> tuple[torch.Tensor, torch.Tensor]:
    """The raw step index shown by the image and by the proprioception."""
    return data[IMAGE][..., 0, 0, 2].long(), data[EEF][..., 1].long()


def held_step(t: torch.Tensor, period: int, phase: int = 0) -> torch.Tensor:
    """max{s <= t : s = 0 or (s + phase) % period = 0}, by brute force."""
    out = torch.zeros_like(t)
    for index, step in enumerate(t.tolist()):
        out.view(-1)[index] = max(s for s in range(step + 1) if s == 0 or (s + phase) % period == 0)
    return out


def test_pixels_every_4_and_proprioception_every_2_steps_exactly():
    env = TransformedEnv(ToyEnv(horizon=10), Compose(StepCounter(), FrameDelay({IMAGE: 4, EEF: 2})))
    rollout = env.rollout(45, break_when_any_done=False)
    for data in (rollout, rollout["next"]):
        t = data["step_count"][..., 0]
        image_step, eef_step = raw_step_of(data)
        assert torch.equal(image_step, 4 * (t // 4))
        assert torch.equal(eef_step, 2 * (t // 2))
    # a reset refreshes everything: the first frame of each episode is the new episode's
    starts = rollout["step_count"][..., 0] == 0
    assert starts.sum() == 5
    assert torch.equal(rollout[EEF][starts][:, 2], torch.arange(5.0))
    check_env_specs(env)


def test_period_one_is_the_identity():
    plain = TransformedEnv(ToyEnv(horizon=6), StepCounter())
    delayed = TransformedEnv(ToyEnv(horizon=6), Compose(StepCounter(), FrameDelay({EEF: 1, IMAGE: 1})))
    plain.set_seed(0)
    delayed.set_seed(0)
    a, b = plain.rollout(20, break_when_any_done=False), delayed.rollout(20, break_when_any_done=False)
    assert torch.equal(a[("next", *EEF)], b[("next", *EEF)]) and torch.equal(
        a[("next", *IMAGE)], b[("next", *IMAGE)]
    )


def test_random_phase_is_one_phase_per_episode_and_all_phases_occur():
    period, horizon, episodes = 4, 12, 40
    delay = FrameDelay({IMAGE: period}, random_phase=True, seed=0)
    env = TransformedEnv(ToyEnv(horizon=horizon), Compose(StepCounter(), delay))
    rollout = env.rollout(horizon * episodes, break_when_any_done=False)["next"]
    t = rollout["step_count"][..., 0].reshape(episodes, horizon)
    shown, _ = raw_step_of(rollout)
    shown = shown.reshape(episodes, horizon)
    phases = []
    for episode in range(episodes):
        matching = [r for r in range(period) if torch.equal(shown[episode], held_step(t[episode], period, r))]
        assert len(matching) == 1, (episode, shown[episode])
        phases += matching
    assert set(phases) == set(range(period))


def test_each_sub_env_holds_relative_to_its_own_resets():
    def check(env):
        rollout = env.rollout(40, break_when_any_done=False)["next"]
        t = rollout["step_count"][..., 0]
        image_step, eef_step = raw_step_of(rollout)
        assert torch.equal(image_step, 4 * (t // 4)) and torch.equal(eef_step, 3 * (t // 3))
        assert not torch.equal(t[0], t[1])  # the sub-envs were reset at different steps
        check_env_specs(env)

    make = [lambda: ToyEnv(horizon=5), lambda: ToyEnv(horizon=7)]
    delay = {IMAGE: 4, EEF: 3}
    outside = TransformedEnv(SerialEnv(2, make), Compose(StepCounter(), FrameDelay(delay)))
    check(outside)
    inside = SerialEnv(
        2,
        [
            lambda h=h: TransformedEnv(ToyEnv(horizon=h), Compose(StepCounter(), FrameDelay(delay)))
            for h in (5, 7)
        ],
    )
    check(inside)


def test_later_transforms_see_the_held_raw_value_not_their_own_output():
    delay = FrameDelay({IMAGE: 4, EEF: 4})
    noise = ObservationNoise([EEF], std=0.01, seed=0)
    env = TransformedEnv(
        ToyEnv(horizon=400, image_size=12),
        Compose(StepCounter(), delay, noise, RandomCrop([IMAGE], 8, seed=0)),
    )
    rollout = env.rollout(399)["next"]
    t = rollout["step_count"][..., 0]
    # the held copy is the raw observation; crops of it still differ between steps
    assert torch.equal(rollout[("frame_delay", *EEF)][..., 1], (4 * (t // 4)).float())
    assert torch.equal(rollout[IMAGE][..., 0, 0, 2].long(), (4 * (t // 4)) % 256)
    assert (rollout[IMAGE][1:4, 0, 0, 0] != rollout[IMAGE][:3, 0, 0, 0]).any()
    # noise is fresh on every step and does not accumulate while a value is held
    residual = rollout[EEF] - rollout[("frame_delay", *EEF)]
    for position in range(4):
        std = residual[t % 4 == position].std().item()
        assert abs(std - 0.01) < 0.0015, (position, std)


def test_invalid_periods_and_replay_buffer_use_are_rejected():
    with pytest.raises(ValueError, match="period"):
        FrameDelay({EEF: 0})
    with pytest.raises(ValueError, match="empty"):
        FrameDelay({})
    with pytest.raises(KeyError, match="wrist"):
        _ = TransformedEnv(ToyEnv(), FrameDelay({("observation", "wrist"): 2})).observation_spec
    with pytest.raises(RuntimeError, match="replay buffer"):
        FrameDelay({EEF: 2})(ToyEnv().reset())
