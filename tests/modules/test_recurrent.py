import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp
from torchrl.modules import GRUModule, LSTMModule

from manipagents.modules import make_actor, make_recurrent_core, set_recurrent_mode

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


def test_make_recurrent_core_kinds_and_sizes():
    lstm = make_recurrent_core(10)
    assert isinstance(lstm, LSTMModule) and lstm.lstm.hidden_size == 400 and lstm.lstm.num_layers == 2
    gru = make_recurrent_core(10, hidden_size=16, num_layers=1, kind="gru")
    assert isinstance(gru, GRUModule) and gru.gru.hidden_size == 16
    with pytest.raises(ValueError, match="transformer"):
        make_recurrent_core(10, kind="transformer")
