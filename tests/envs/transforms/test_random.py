"""The TensorDict random streams: SplitMix64 against a plain-Python reference."""

import torch

from manipagents.envs.transforms._random import splitmix64, uniform

MASK = (1 << 64) - 1
GAMMA = 0x9E3779B97F4A7C15


def reference_splitmix64(state: int, n: int) -> list[int]:
    """SplitMix64 as published (Steele et al. 2014), on Python integers."""
    out = []
    for _ in range(n):
        state = (state + GAMMA) & MASK
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK
        out.append(z ^ (z >> 31))
    return out


def to_unsigned(values: torch.Tensor) -> list[int]:
    return [v & MASK for v in values.tolist()]


def test_splitmix64_matches_reference_including_negative_states():
    seeds = [0, 1, 1234567, -1, -(2**63), 2**63 - 1]
    for seed in seeds:
        expected = reference_splitmix64(seed & MASK, 5)
        counters = torch.tensor(seed) + torch.arange(1, 6) * torch.tensor(GAMMA - (1 << 64))
        assert to_unsigned(splitmix64(counters)) == expected
    # the reference's first outputs from seed 0 (published test vector)
    assert reference_splitmix64(0, 1) == [0xE220A8397B1DCDAF]


def test_uniform_is_the_top_53_bits_and_advances_the_state():
    state = torch.tensor([[42], [-7]])
    u, new_state = uniform(state, 4)
    for row, seed in enumerate([42, -7]):
        bits = reference_splitmix64(seed & MASK, 4)
        assert u[row].tolist() == [(b >> 11) / 2.0**53 for b in bits]
    # drawing 4 then 3 numbers equals drawing 7 at once
    u_next, _ = uniform(new_state, 3)
    u_all, _ = uniform(state, 7)
    assert torch.equal(torch.cat([u, u_next], dim=-1), u_all)


def test_uniform_moments_within_four_sigma():
    n = 200_000
    u, _ = uniform(torch.tensor([[3]]), n)
    assert u.min() >= 0 and u.max() < 1
    # mean 1/2 with sd sqrt(1/12 / n); variance 1/12 with sd sqrt(1/180 / n)
    assert abs(u.mean().item() - 0.5) < 4 * (1 / 12 / n) ** 0.5
    assert abs(u.var().item() - 1 / 12) < 4 * (1 / 180 / n) ** 0.5
