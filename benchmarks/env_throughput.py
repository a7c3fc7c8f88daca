"""Environment throughput, side by side in one run: our Lift, dm_control's Jaco, robosuite's Lift,
and our TorchRL path against our gymnasium API.

Every environment steps with uniformly random actions on one pinned CPU core (one thread
for numpy / torch / the software renderer); the figure is the median over ``--repeats``
runs of ``--steps`` steps (resets are not timed). robosuite 1.5.2 needs ``mujoco<4``, so
it runs in its own virtualenv: pass its interpreter with ``--robosuite-python`` (or the
``ROBOSUITE_PYTHON`` environment variable); without one that row is skipped.

    python benchmarks/env_throughput.py --robosuite-python robosuite-venv/bin/python
    python benchmarks/env_throughput.py --section torchrl   # only the TorchRL comparison
    python benchmarks/env_throughput.py --section torchrl --out benchmarks/results/env_throughput-torchrl-DATE.txt

Rows: ours (gymnasium API, low-dim, random actions and proficient scripted grasps; two
84x84 cameras), dm_control ``lift_brick_features`` (the ``manipulation`` suite's raw
``Environment.step``), robosuite ``Lift`` (Panda, default OSC_POSE controller, low-dim;
one 84x84 camera with ``--robosuite-camera``). Ratios are printed against robosuite and
dm_control.

The TorchRL section times ``env.rollout(n, policy)`` and a ``Collector`` batch (the path of
online training, built with the online trainer's options), both with a policy that replays
pre-drawn random actions as the gymnasium loop does, for ``make_env``
with 1 and 8 envs and the batched ``ManipulationTorchEnv(num_envs=N)``, wrapped as ``make_env``
wraps it (the env counts its steps and marks episode starts itself, ``horizon=``; the
``Collector`` is the online trainer's ``LocalCollector``), plus the 8-env Collector row under
TorchRL's ``StepCounter`` + ``InitTracker`` instead (what that counting saves), against our
gymnasium API: one env in a plain
loop, and ``gymnasium.vector.SyncVectorEnv`` of as many envs as each TorchRL row steps (the
"matched" ratio: the same physics work, so only the API differs; stepping N MuJoCo models
in turn is itself slower per step than one, through either API). The "floor" rows run the
same envs with tasks that return a cached step instead of stepping MuJoCo, through
``env.rollout`` and through the ``Collector``: the cost of TorchRL's per-step work plus our
wrapper, which bounds the ratio at about ``t_gym / (t_gym + t_floor)``. Every row steps
episodes of ``EPISODE`` steps (Lift's training episodes in the online preset) and resets
between them, through its own API
(``TimeLimit`` and autoreset for gymnasium, the env's horizon for TorchRL), so that every
row does the same work, resets included. Rows run in alternating rounds; wall-clock and
process-CPU rates are both reported (on a shared machine the CPU-time ratio is the
steadier one). Within a round each TorchRL row runs back to back with its matched
gymnasium row, in alternating order, and the "paired" column is the median over rounds of
those pairs' CPU ratios: a machine whose speed drifts within a run moves the per-row
medians apart, but seldom changes speed between two adjacent timings.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import recorded  # noqa: E402

#: steps per episode of every row of the TorchRL section
EPISODE = 100

ROBOSUITE_SCRIPT = r"""
import json, os, sys, time
os.sched_setaffinity(0, {int(sys.argv[1])})
import numpy as np
import robosuite as suite
steps, repeats, camera = int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
env = suite.make("Lift", robots="Panda", has_renderer=False, has_offscreen_renderer=camera,
                 use_camera_obs=camera, camera_names="agentview", camera_heights=84, camera_widths=84,
                 control_freq=20, horizon=10**9, ignore_done=True, reward_shaping=False)
low, high = env.action_spec
rng = np.random.default_rng(0)
rates = []
for _ in range(repeats):
    env.reset()
    actions = rng.uniform(low, high, (steps, len(low)))
    start = time.perf_counter()
    for a in actions:
        env.step(a)
    rates.append(steps / (time.perf_counter() - start))
print(json.dumps(rates))
"""


def _median_rate(step, reset, steps: int, repeats: int, action_dim: int, low=-1.0, high=1.0) -> float:
    rng = np.random.default_rng(0)
    rates = []
    for _ in range(repeats):
        reset()
        actions = rng.uniform(low, high, (steps, action_dim)).astype(np.float32)
        start = time.perf_counter()
        for a in actions:
            step(a)
        rates.append(steps / (time.perf_counter() - start))
    return statistics.median(rates)


def ours(obs_mode: str, steps: int, repeats: int) -> float:
    from manipagents.envs import Lift

    env = Lift(obs_mode=obs_mode, terminate_on_success=False)
    env.reset(seed=0)
    return _median_rate(env.step, lambda: env.reset(), steps, repeats, 7)


def ours_demonstrations(steps: int, repeats: int) -> float:
    """Lift driven by the proficient scripted operator (reach, grasp, lift: contacts);
    only ``env.step`` is timed."""
    from manipagents.envs import Lift
    from manipagents.envs.demonstrators import make_demonstrator

    env = Lift()
    rates = []
    for repeat in range(repeats):
        timed, done, episode = 0.0, 0, 0
        while done < steps:
            obs, _ = env.reset(seed=1000 * repeat + episode)
            operator = make_demonstrator("Lift", "ph", seed=episode)
            operator.reset(obs)
            episode += 1
            terminated = False
            while not terminated and done < steps:
                action = operator.act(obs)
                start = time.perf_counter()
                obs, _, terminated, _, _ = env.step(action)
                timed += time.perf_counter() - start
                done += 1
        rates.append(steps / timed)
    return statistics.median(rates)


def _rates(run, steps: int) -> tuple[float, float]:
    """(wall-clock, process-CPU) steps/s of ``run()``, which makes ``steps`` env steps."""
    wall, cpu = time.perf_counter(), time.process_time()
    run()
    return steps / (time.perf_counter() - wall), steps / (time.process_time() - cpu)


def _gym_runner(num_envs: int, steps: int):
    """A timed run of ``steps`` env steps through the gymnasium API (``SyncVectorEnv`` for several),
    in episodes of ``EPISODE`` steps."""
    import gymnasium

    from manipagents.envs import Lift

    def lift():
        return gymnasium.wrappers.TimeLimit(Lift(terminate_on_success=False), EPISODE)

    rng = np.random.default_rng(0)
    if num_envs == 1:
        env = lift()
        actions = rng.uniform(-1, 1, (steps, 7)).astype(np.float32)

        def step(a):
            if env.step(a)[3]:  # truncated at EPISODE steps
                env.reset()
    else:
        env = gymnasium.vector.SyncVectorEnv([lift] * num_envs)  # resets ended envs on their next step
        actions = rng.uniform(-1, 1, (steps // num_envs, num_envs, 7)).astype(np.float32)
        step = env.step
    env.reset(seed=0)

    def run():
        for a in actions:
            step(a)

    return run, len(actions) * num_envs


def _num_envs(env) -> int:
    """Envs a TorchRL env steps at once (1 for an unbatched env)."""
    return int(np.prod(env.batch_size)) if env.batch_size else 1


class _ReplayPolicy:
    """A policy that sets pre-drawn actions in turn, as the gymnasium loop steps them."""

    def __init__(self, actions) -> None:
        self.actions, self.t = actions, 0

    def __call__(self, tensordict):
        tensordict.set("action", self.actions[self.t % len(self.actions)])
        self.t += 1
        return tensordict


def _torchrl_runner(env, steps: int):
    """A timed ``env.rollout`` of ``steps`` env steps whose policy replays pre-drawn random actions."""
    import torch

    num_envs = _num_envs(env)
    batch_steps = steps // num_envs
    actions = torch.rand(batch_steps, *env.action_spec.shape, generator=torch.Generator().manual_seed(0)) * 2 - 1
    env.set_seed(0)

    policy = _ReplayPolicy(actions)  # a run takes every action once, so each run replays them from the first

    def run():
        env.rollout(batch_steps, policy, break_when_any_done=False)

    env.rollout(3)  # warm-up: first reset and spec caches
    return run, batch_steps * num_envs


def _collector_runner(env, steps: int):
    """A timed batch of ``steps`` env frames from the online trainer's local collector (``LocalCollector``
    with ``LOCAL_COLLECTOR_OPTIONS``: preallocated buffers, CPU, policy versions tagged per batch),
    whose policy replays pre-drawn random actions."""
    import torch

    from manipagents.trainers.collectors import LOCAL_COLLECTOR_OPTIONS, LocalCollector

    num_envs = _num_envs(env)
    frames = steps // num_envs * num_envs
    actions = torch.rand(frames // num_envs, *env.action_spec.shape, generator=torch.Generator().manual_seed(0)) * 2 - 1
    env.set_seed(0)
    # the replaying policy has no parameters to find the device of: trusted to act on the CPU
    collector = LocalCollector(env, _ReplayPolicy(actions), frames_per_batch=frames, total_frames=-1,
                               split_trajs=False, trust_policy=True, **LOCAL_COLLECTOR_OPTIONS)
    batches = iter(collector)
    next(batches)  # warm-up: the first reset and the buffers
    return lambda: next(batches), frames


def _physics_free(env):
    """``env`` whose tasks return their first step's output instead of stepping MuJoCo."""
    for task in env.tasks:
        out = task.step(np.zeros(7, np.float32))
        task.step = lambda action, out=out: out
    return env


def torchrl_path(steps: int, repeats: int, batch_sizes: list[int]) -> dict[str, dict[str, float]]:
    """Gymnasium API vs the TorchRL path, rows timed in alternating rounds (medians)."""
    import torch
    from manipagents.envs import make_env
    from manipagents.envs.torchrl_env import ManipulationTorchEnv, wrap_env

    torch.set_num_threads(1)
    horizon = EPISODE
    task = dict(terminate_on_success=False)

    def batch(n, physics=True, counted=True):
        """``n`` tasks (``None``: one unbatched) in one ``ManipulationTorchEnv``, wrapped as ``make_env`` does (or under
        ``StepCounter`` + ``InitTracker`` with ``counted=False``)."""
        env = ManipulationTorchEnv("Lift", num_envs=n, horizon=horizon if counted else None, **task)
        env = env if physics else _physics_free(env)
        return wrap_env(lambda: env, horizon=None if counted else horizon)

    def gym_vector(n: int) -> str:
        return f"gymnasium SyncVectorEnv, {n} envs"

    rows = {"gymnasium, 1 env": _gym_runner(1, steps)}
    for n in sorted({8, *batch_sizes}):
        rows[gym_vector(n)] = _gym_runner(n, steps)
    rows["TorchRL make_env, 1 env"] = _torchrl_runner(make_env("Lift", seed=0, horizon=horizon, **task), steps)
    matched = {"TorchRL make_env, 1 env": "gymnasium, 1 env"}  # the gymnasium row stepping as many envs
    eight = make_env("Lift", num_envs=8, seed=0, horizon=horizon, **task)
    name = f"TorchRL make_env, 8 envs ({type(eight.base_env).__name__})"
    rows[name], matched[name] = _torchrl_runner(eight, steps), gym_vector(8)
    for n in batch_sizes:
        name = f"TorchRL ManipulationTorchEnv(num_envs={n})"
        rows[name], matched[name] = _torchrl_runner(batch(n), steps), gym_vector(n)
        name = f"TorchRL Collector, ManipulationTorchEnv(num_envs={n})"
        rows[name], matched[name] = _collector_runner(batch(n), steps), gym_vector(n)
    name = "TorchRL Collector, 8 envs, StepCounter + InitTracker"
    rows[name], matched[name] = _collector_runner(batch(8, counted=False), steps), gym_vector(8)
    floors, collector_floors = {}, {}
    for n in [None, *batch_sizes]:
        floors[n or 1] = f"floor: same, physics-free, {n or 1} env{'s' if n else ''}"
        rows[floors[n or 1]] = _torchrl_runner(batch(n, physics=False), steps)
    for n in batch_sizes:
        collector_floors[n] = f"floor: Collector, physics-free, {n} envs"
        rows[collector_floors[n]] = _collector_runner(batch(n, physics=False), steps)

    # Each round times every row; a TorchRL row runs back to back with its matched gymnasium row
    # (in alternating order), and their CPU ratio is one paired sample: the machine's speed drifts
    # within a run by more than the two APIs differ, but seldom between two adjacent timings.
    samples: dict[str, list[tuple[float, float]]] = {name: [] for name in rows}
    paired: dict[str, list[float]] = {name: [] for name in matched}
    for round_ in range(repeats):
        for name, (run, n_steps) in rows.items():
            if name not in matched and name not in matched.values():
                samples[name].append(_rates(run, n_steps))
        for name, anchor_name in matched.items():
            order = (anchor_name, name) if round_ % 2 == 0 else (name, anchor_name)
            timed = {}
            for row in order:
                run, n_steps = rows[row]
                timed[row] = _rates(run, n_steps)
                samples[row].append(timed[row])
            paired[name].append(timed[name][1] / timed[anchor_name][1])
    results = {
        name: {"wall": statistics.median(w for w, _ in v), "cpu": statistics.median(c for _, c in v)}
        for name, v in samples.items()
    }
    anchor = results["gymnasium, 1 env"]
    print(f"\n{'TorchRL path vs gymnasium (Lift low-dim)':52s} {'steps/s':>9s} {'ratio':>6s} "
          f"{'CPU steps/s':>12s} {'ratio':>6s} {'matched':>8s} {'paired':>7s}")
    for name, r in results.items():
        r["ratio_wall"], r["ratio_cpu"] = r["wall"] / anchor["wall"], r["cpu"] / anchor["cpu"]
        line = f"{name:52s} {r['wall']:9.1f} {r['ratio_wall']:6.2f} {r['cpu']:12.1f} {r['ratio_cpu']:6.2f}"
        if name in matched:
            r["ratio_matched_cpu"] = r["cpu"] / results[matched[name]]["cpu"]
            r["ratio_paired_cpu"] = statistics.median(paired[name])
            r["ratio_paired_cpu_range"] = [min(paired[name]), max(paired[name])]
            line += f" {r['ratio_matched_cpu']:8.2f} {r['ratio_paired_cpu']:7.2f}"
        print(line)
    print("ratios: steps/s over the gymnasium loop of one env; matched: CPU steps/s over the gymnasium row "
          "stepping as many envs (1 env, or SyncVectorEnv of N); paired: median over rounds of the same CPU "
          "ratio timed back to back")
    gym_time = 1.0 / anchor["cpu"]
    for what, named in (("wrapper's", floors), ("Collector's", collector_floors)):
        for n, name in named.items():
            floor_time = 1.0 / results[name]["cpu"]
            print(f"best ratio the {what} per-step work allows with {n:2d} env{'s' if n > 1 else ' '}: "
                  f"{gym_time / (gym_time + floor_time):.2f} (t_gym / (t_gym + t_floor), CPU time)")
    return results


def dm_control_lift_brick(steps: int, repeats: int) -> float:
    from dm_control import manipulation

    env = manipulation.load("lift_brick_features", seed=0)
    spec = env.action_spec()

    def step(action):
        if env.step(action).last():
            env.reset()

    return _median_rate(step, env.reset, steps, repeats, spec.shape[0], spec.minimum, spec.maximum)


def robosuite_lift(python: str, core: int, steps: int, repeats: int, camera: bool) -> float:
    out = subprocess.run(
        [python, "-c", ROBOSUITE_SCRIPT, str(core), str(steps), str(repeats), "1" if camera else "0"],
        check=True, capture_output=True, text=True,
        env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
    )
    return statistics.median(json.loads(out.stdout.strip().splitlines()[-1]))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="steps per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per environment (median)")
    parser.add_argument("--core", type=int, default=0, help="CPU core to pin to")
    parser.add_argument("--section", choices=("all", "anchors", "torchrl"), default="all",
                        help="the anchor table, the TorchRL-vs-gymnasium table, or both")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[8],
                        help="num_envs of the batched ManipulationTorchEnv rows")
    parser.add_argument("--robosuite-python", default=os.environ.get("ROBOSUITE_PYTHON"),
                        help="python of a virtualenv with robosuite 1.5.2 and mujoco<4")
    parser.add_argument("--robosuite-camera", action="store_true", help="also time robosuite with one camera")
    parser.add_argument("--json", help="write the figures to this file")
    parser.add_argument("--out", type=Path, help="also write the output, with its provenance header, to this file")
    args = parser.parse_args(argv)
    os.sched_setaffinity(0, {args.core})
    results: dict = {}
    with recorded(args.out, extra=f"pinned to core {args.core}, 1 thread"):
        if args.section in ("all", "anchors"):
            results["anchors"] = anchors(args)
        if args.section in ("all", "torchrl"):
            results["torchrl"] = torchrl_path(args.steps, args.repeats, args.batch_sizes)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return results


def anchors(args: argparse.Namespace) -> dict[str, float]:
    """Our tasks through the gymnasium API against dm_control and robosuite."""
    image_steps = max(args.steps // 4, 100)
    results: dict[str, float] = {}
    rows = [
        ("ours Lift low-dim (gymnasium)", lambda: ours("low_dim", args.steps, args.repeats)),
        ("ours Lift low-dim, scripted grasps (gymnasium)", lambda: ours_demonstrations(args.steps, args.repeats)),
        ("ours Lift two 84x84 cameras (gymnasium)", lambda: ours("image", image_steps, args.repeats)),
        ("dm_control lift_brick_features", lambda: dm_control_lift_brick(args.steps, args.repeats)),
    ]
    if args.robosuite_python:
        rows.append(("robosuite Lift (Panda, OSC) low-dim",
                     lambda: robosuite_lift(args.robosuite_python, args.core, max(args.steps // 5, 100),
                                            args.repeats, False)))
        if args.robosuite_camera:
            rows.append(("robosuite Lift (Panda, OSC) one 84x84 camera",
                         lambda: robosuite_lift(args.robosuite_python, args.core, 100, args.repeats, True)))
    for name, run in rows:
        results[name] = run()
        print(f"{name:48s} {results[name]:9.1f} steps/s", flush=True)
    ours_low = results["ours Lift low-dim (gymnasium)"]
    dm_control = results["dm_control lift_brick_features"]
    print(f"\nours low-dim / dm_control lift_brick_features: {ours_low / dm_control:.2f}x")
    for name in [n for n in results if n.startswith("robosuite")]:
        print(f"ours low-dim / {name}: {ours_low / results[name]:.1f}x")
    return results


if __name__ == "__main__":
    sys.exit(main() and 0)
