"""Our padded windows against LeRobotDataset's ``delta_timestamps`` windows and ``_is_pad``.

Both clamp a window to its episode and repeat the edge frame, so for every anchor frame
the values and the padding mask must agree exactly (low-dim and PNG images).
"""

from __future__ import annotations

import pytest
import torch

lerobot_dataset = pytest.importorskip(
    "lerobot.datasets.lerobot_dataset",
    reason="needs lerobot 0.4.x, the cross-check reference, which the [dev] extra installs on Python 3.10/3.11 only",
)  # the fixtures are written by lerobot itself

from manipagents.data import load_lerobot, make_replay_buffer  # noqa: E402
from tests.data.fixtures import CAMERA, write_lerobot_dataset  # noqa: E402

FPS = 10
LENGTHS = (6, 13, 4)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot") / "ds"
    write_lerobot_dataset(root, lengths=LENGTHS, camera_dtype="image", fps=FPS)
    return root


@pytest.mark.parametrize("frame_stack, seq_len", [(1, 10), (3, 5)])
def test_sequence_windows_equal_lerobot_delta_timestamps(dataset, tmp_path, frame_stack, seq_len):
    offsets = list(range(-(frame_stack - 1), seq_len))
    keys = ["observation.state", "action", CAMERA]
    reference = lerobot_dataset.LeRobotDataset(
        "test/fixture", root=dataset, delta_timestamps={k: [o / FPS for o in offsets] for k in keys},
        video_backend="pyav",
    )
    source = load_lerobot(dataset, cache_dir=tmp_path / "cache")
    rb = make_replay_buffer(source, "sequence", batch_size=1, seq_len=seq_len, frame_stack=frame_stack)
    ours = rb.storage.get(torch.arange(source.num_frames))
    camera_key = tuple(CAMERA.split("."))
    for row in range(source.num_frames):
        item = reference[row]
        torch.testing.assert_close(ours["observation", "state"][row], item["observation.state"], rtol=0, atol=0)
        torch.testing.assert_close(ours["action"][row], item["action"], rtol=0, atol=0)
        # LeRobot returns CHW floats in [0, 1]; we keep HWC uint8
        image = ours[camera_key][row].permute(0, 3, 1, 2).float() / 255
        torch.testing.assert_close(image, item[CAMERA], rtol=0, atol=1e-6)
        for key in keys:
            assert ours["is_pad"][row].tolist() == item[f"{key}_is_pad"].tolist()
