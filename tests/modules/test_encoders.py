import pytest
import torch
import torchvision

from manipagents.modules import ObservationEncoder, ResNet18Conv, ShallowConv, VisualCore

EEF = ("observation", "robot0_eef_pos")
QUAT = ("observation", "robot0_eef_quat")
OBJ = ("observation", "object")
AGENT = ("observation", "images", "agentview")
WRIST = ("observation", "images", "robot0_eye_in_hand")


def test_keys_are_recorded_low_dim_sorted_then_images_sorted():
    encoder = ObservationEncoder(
        {WRIST: (32, 32, 3), QUAT: (4,), AGENT: (32, 32, 3), OBJ: (10,), EEF: (3,)},
        image_core="shallow_conv",
        image_feature_dim=16,
    )
    assert encoder.in_keys == [OBJ, EEF, QUAT, AGENT, WRIST]
    assert encoder.out_dim == 10 + 3 + 4 + 2 * 16


def test_low_dim_values_are_concatenated_in_key_order():
    encoder = ObservationEncoder({QUAT: (4,), EEF: (3,), "gripper": (2, 1)})
    eef, grip, quat = torch.randn(5, 3), torch.randn(5, 2, 1), torch.randn(5, 4)
    assert encoder.in_keys == ["gripper", EEF, QUAT]
    out = encoder(grip, eef, quat.double())
    torch.testing.assert_close(out, torch.cat([grip.reshape(5, 2), eef, quat], -1))
    assert out.dtype == torch.float32


def test_leading_dims_and_uint8_scaling():
    encoder = ObservationEncoder({EEF: (3,), AGENT: (40, 40, 3)}, image_core="shallow_conv").eval()
    eef = torch.randn(2, 4, 3)
    images = torch.randint(0, 256, (2, 4, 40, 40, 3), dtype=torch.uint8)
    out = encoder(eef, images)
    assert out.shape == (2, 4, encoder.out_dim)
    flat = encoder(eef.reshape(8, 3), images.reshape(8, 40, 40, 3)).reshape(2, 4, -1)
    torch.testing.assert_close(out, flat)
    torch.testing.assert_close(out, encoder(eef, images.float() / 255.0))


def test_eval_crop_is_the_centre_crop_and_training_crops_vary():
    cropping = ObservationEncoder({AGENT: (84, 84, 3)}, image_core="shallow_conv", crop_size=76)
    whole = ObservationEncoder({AGENT: (76, 76, 3)}, image_core="shallow_conv")
    whole.load_state_dict(cropping.state_dict())
    images = torch.randint(0, 256, (3, 84, 84, 3), dtype=torch.uint8)
    cropping.eval()
    torch.testing.assert_close(cropping(images), whole(images[:, 4:80, 4:80]))
    cropping.train()
    assert not torch.allclose(cropping(images), cropping(images))


def test_resnet18_core_is_torchvision_trunk_with_spatial_softmax():
    trunk = ResNet18Conv()
    reference = torchvision.models.resnet18(weights=None)
    n_reference = sum(p.numel() for name, p in reference.named_parameters() if not name.startswith("fc."))
    assert sum(p.numel() for p in trunk.parameters()) == n_reference
    assert trunk(torch.zeros(1, 3, 76, 76)).shape == (1, 512, 3, 3)
    core = VisualCore((3, 76, 76), num_keypoints=64, feature_dim=64)
    assert core.pool.num_keypoints == 64 and core.project.in_features == 128
    assert core(torch.rand(2, 3, 76, 76)).shape == (2, 64)


def test_shallow_conv_follows_zhu_appendix_a():
    convs = [m for m in ShallowConv() if isinstance(m, torch.nn.Conv2d)]
    assert [(c.out_channels, c.kernel_size, c.stride) for c in convs] == [(16, (8, 8), (4, 4)), (32, (4, 4), (2, 2))]
    assert ShallowConv()(torch.zeros(1, 3, 84, 84)).shape == (1, 32, 9, 9)
    core = VisualCore((3, 84, 84), core="shallow_conv", feature_dim=128)
    assert core.project[0].in_features == 32 * 9 * 9 and core(torch.rand(2, 3, 84, 84)).shape == (2, 128)


def test_the_pooling_can_be_chosen_independently_of_the_trunk():
    keypoints = VisualCore((3, 84, 84), core="shallow_conv", pool="spatial_softmax", num_keypoints=16, feature_dim=8)
    assert keypoints.pool.num_keypoints == 16 and keypoints.project.in_features == 32
    # the keypoints are expected image coordinates in [-1, 1] (x, y per keypoint)
    points = keypoints.pool(keypoints.trunk(torch.rand(2, 3, 84, 84))).flatten(1)
    assert points.shape == (2, 32) and points.abs().max() <= 1
    flat = VisualCore((3, 76, 76), core="resnet18", pool="flatten", feature_dim=8)
    assert flat.pool is None and flat.project[0].in_features == 512 * 3 * 3
    with pytest.raises(ValueError, match="unknown image pool"):
        VisualCore((3, 76, 76), pool="mean")


@pytest.mark.parametrize(("core", "pool"), [("resnet18", None), ("shallow_conv", None), ("shallow_conv", "spatial_softmax")])
def test_every_visual_core_parameter_gets_a_gradient(core, pool):
    encoder = ObservationEncoder(
        {EEF: (3,), AGENT: (64, 64, 3), WRIST: (64, 64, 3)},
        image_core=core,
        image_pool=pool,
        learnable_temperature=True,
    )
    out = encoder(torch.randn(4, 3), torch.rand(4, 64, 64, 3), torch.rand(4, 64, 64, 3))
    (out[:, 3:] ** 2).sum().backward()
    params = dict(encoder.named_parameters())
    assert any("log_temperature" in n for n in params) == (core == "resnet18" or pool == "spatial_softmax")
    for name, p in params.items():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_bad_inputs_are_reported_with_the_key():
    encoder = ObservationEncoder({EEF: (3,), OBJ: (10,)})
    with pytest.raises(ValueError, match="robot0_eef_pos"):
        encoder(torch.zeros(2, 10), torch.zeros(2, 4))
    with pytest.raises(ValueError, match="expects 2 inputs"):
        encoder(torch.zeros(2, 10))
    with pytest.raises(ValueError, match="unknown image_core"):
        ObservationEncoder({AGENT: (84, 84, 3)}, image_core="vit")
    with pytest.raises(ValueError, match="crop_size"):
        ObservationEncoder({AGENT: (84, 84, 3)}, crop_size=90)
