"""Environment throughput, side by side in one run: our Lift, dm_control's Jaco, robosuite's Lift.

Every environment steps with uniformly random actions on one pinned CPU core (one thread
for numpy / torch / the software renderer); the figure is the median over ``--repeats``
runs of ``--steps`` steps (resets are not timed). robosuite 1.5.2 needs ``mujoco<4``, so
it runs in its own virtualenv: pass its interpreter with ``--robosuite-python`` (or the
``ROBOSUITE_PYTHON`` environment variable); without one that row is skipped.

    python benchmarks/env_throughput.py --robosuite-python robosuite-venv/bin/python

Rows: ours (gymnasium API, low-dim, random actions and proficient scripted grasps; TorchRL
``make_env``; two 84x84 cameras), dm_control
``lift_brick_features`` (the ``manipulation`` suite's raw ``Environment.step``), robosuite
``Lift`` (Panda, default OSC_POSE controller, low-dim; one 84x84 camera with
``--robosuite-camera``). Ratios are printed against robosuite and dm_control.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LP_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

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


def ours_torchrl(steps: int, repeats: int) -> float:
    import torch

    from manipagents.envs import make_env

    torch.set_num_threads(1)
    env = make_env("Lift", seed=0, horizon=10**9, terminate_on_success=False)
    state = {"td": env.reset()}

    def step(action):
        td = state["td"]
        td["action"] = torch.from_numpy(action)
        state["td"] = env.step(td)["next"]

    return _median_rate(step, lambda: state.update(td=env.reset()), steps, repeats, 7)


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


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000, help="steps per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per environment (median)")
    parser.add_argument("--core", type=int, default=0, help="CPU core to pin to")
    parser.add_argument("--robosuite-python", default=os.environ.get("ROBOSUITE_PYTHON"),
                        help="python of a virtualenv with robosuite 1.5.2 and mujoco<4")
    parser.add_argument("--robosuite-camera", action="store_true", help="also time robosuite with one camera")
    parser.add_argument("--json", help="write the figures to this file")
    args = parser.parse_args(argv)
    os.sched_setaffinity(0, {args.core})
    image_steps = max(args.steps // 4, 100)
    results: dict[str, float] = {}
    rows = [
        ("ours Lift low-dim (gymnasium)", lambda: ours("low_dim", args.steps, args.repeats)),
        ("ours Lift low-dim, scripted grasps (gymnasium)", lambda: ours_demonstrations(args.steps, args.repeats)),
        ("ours Lift low-dim (TorchRL make_env)", lambda: ours_torchrl(args.steps, args.repeats)),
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
    print(f"\nours low-dim / dm_control lift_brick_features: {ours_low / results['dm_control lift_brick_features']:.2f}x")
    for name in [n for n in results if n.startswith("robosuite")]:
        print(f"ours low-dim / {name}: {ours_low / results[name]:.1f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return results


if __name__ == "__main__":
    sys.exit(main() and 0)
