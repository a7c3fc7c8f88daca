import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp
from torchrl.modules import GRUModule, LSTMModule

from manipagents.modules import RecurrentCore, make_actor, set_recurrent_mode

OBS = ("observation", "robot0_eef_pos")


def _window(batch=3, steps=7):
    is_init = torch.zeros(batch, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, 4] = True  # a new episode starts inside the second window
    return TensorDict({OBS: torch.randn(batch, steps, 3), "is_init": is_init}, [batch, steps])


@pytest.mark.parametrize("kind", ["lstm", "gru"])
def test_window_mode_equals_step_by_step_unroll(kind):
    actor = make_actor({OBS: (3,)}, 2, head="gmm", mlp_dims=(), rnn={"hidden_size": 12, "kind": kind})
    window = _window()
    with set_recurrent_mode(True):
        expected = actor.get_dist_params(window.copy())["loc"]
    step = window[:, 0].clone()
    locs = []
    for t in range(window.shape[1]):
        step.update(window[:, t].select(OBS, "is_init"))
        out = actor.get_dist_params(step)
        locs.append(out["loc"])
        step = step_mdp(out, keep_other=True, exclude_action=False)
    torch.testing.assert_close(torch.stack(locs, 1), expected, atol=1e-5, rtol=0)
    # without the reset at step 4, the second window's later outputs would differ
    window["is_init"][1, 4] = False
    with set_recurrent_mode(True):
        unreset = actor.get_dist_params(window.copy())["loc"]
    assert not torch.allclose(unreset[1, 4:], expected[1, 4:], atol=1e-4)
    torch.testing.assert_close(unreset[1, :4], expected[1, :4])


@pytest.mark.parametrize("kind", ["lstm", "gru"])
def test_core_matches_torchrl_rnn_modules(kind):
    """Same weights, same windows (with an inner reset) and same steps as TorchRL's modules."""
    ours = RecurrentCore(4, hidden_size=6, num_layers=2, kind=kind, in_key="x", out_key="y")
    reference_cls = LSTMModule if kind == "lstm" else GRUModule
    reference = reference_cls(input_size=4, hidden_size=6, num_layers=2, in_key="x", out_key="y")
    getattr(reference, kind).load_state_dict(ours.rnn.state_dict())
    is_init = torch.zeros(2, 3, 5, 1, dtype=torch.bool)
    is_init[..., 0, :] = True
    is_init[1, 2, 3] = True
    window = TensorDict({"x": torch.randn(2, 3, 5, 4), "is_init": is_init}, [2, 3, 5])
    with set_recurrent_mode(True):
        torch.testing.assert_close(ours(window.clone())["y"], reference(window.clone())["y"])
    state = torch.randn(2, 3, 2, 6)
    step = TensorDict({"x": torch.randn(2, 3, 4), "is_init": is_init[..., 1, :]}, [2, 3])
    step.update({key: state for key in ours.state_keys})
    step["is_init"][0, 1] = True
    mine, theirs = ours(step.clone()), reference(step.clone())
    for key in ours.out_keys:
        torch.testing.assert_close(mine[key], theirs[key])
    assert ours.make_tensordict_primer().primers[ours.state_keys[0]].shape == (2, 6)


def test_core_options_and_errors():
    lstm = RecurrentCore(10)
    assert lstm.rnn.hidden_size == 400 and lstm.rnn.num_layers == 2
    assert lstm.state_keys == ["recurrent_state_h", "recurrent_state_c"]
    assert RecurrentCore(10, kind="gru", state_key="goal_state").state_keys == ["goal_state"]
    with pytest.raises(ValueError, match="transformer"):
        RecurrentCore(10, kind="transformer")
    with pytest.raises(KeyError, match="InitTracker"):
        lstm(TensorDict({"embedding": torch.zeros(2, 10)}, [2]))
