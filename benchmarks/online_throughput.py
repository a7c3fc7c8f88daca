"""Online training throughput on every collector backend, against a plain gymnasium vector-env loop, in one run.

Rows: the GAIL + PPO training loop (`train_online`, the `gail_ppo/low_dim/lift` preset:
8 envs x K = 25 steps per batch, 10 PPO, 5 discriminator updates per batch, no evaluation)
with `collector.backend` local (1 worker), multiprocess and ray (1 and 2 workers each,
the 8 envs split between them; with `--envs-per-worker N` every worker steps N envs
instead, so a 2-worker batch holds twice the frames: weak scaling, as adding workers adds
envs in Zhu et al.). For each: collected env frames/s of the whole loop
(collection + updates), frames/s of collection alone, and the share of wall time in
collection and in the updates, from the trainer's own `time/collect_s` / `time/update_s`
(the first batch, which warms the workers up, is left out; starting the workers is not
timed). Scaling efficiency = 2 workers' rate / (2 x 1 worker's rate).

The anchor: `gymnasium.vector.SyncVectorEnv` of as many `manipagents/Lift-v0` envs as the
local row steps, stepped by the same policy network (LSTM, untrained), with the same
observations (privileged state included), staged reward and episode starts (the preset's
demonstration curriculum: a stored state with probability 1 - eps, drawn by the same
`draw_start`), in a plain loop. Every process uses one torch thread.

Each round runs the anchor before and after every row (anchor, local, anchor,
multiprocess, anchor, ...), and each ratio is the row's rate over the mean of the two
anchor runs around it, so a drift of the machine's speed during the round reaches a row
and its anchor alike; the table gives the medians over `--rounds` rounds, with the
per-round collection ratios beside them (each anchor run steps a fresh, untrained network
of its own, so these ratios also carry the difference in physics cost between its weights
and the training policy's). The machine's speed also moves within a row, by
more than the two loops differ on a shared machine, so each row is also paired batch by
batch: after every batch of the training loop (its updates and logging done, through
`train_online(callbacks=...)`) one anchor batch of as many frames runs, stepped by the
training policy's weights of that moment (loaded into the anchor's copy of the network),
and the `paired` column is the median, over every timed batch of every round, of the
anchor batch's seconds over that batch's collection seconds. The weights matter: the
physics costs more where the arm pushes against the table or the cube, and two
untrained networks of different initial weights drive the arm differently. A control
row checks that design on itself every round: a second anchor loop in place of the
training loop, both with the same weights, and between its batches an update phase as
long as the first row's; its paired ratios centre on 1 when the design favours neither
side.

    python benchmarks/online_throughput.py                     # ~5 minutes on 2 cores
    python benchmarks/online_throughput.py --rounds 5 --out benchmarks/results/online_throughput-DATE.txt
    python benchmarks/online_throughput.py --rounds 5 --envs-per-worker 16
    python benchmarks/online_throughput.py algo.curriculum=false --backends local   # random starts in both loops
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import header_lines, load_average  # noqa: E402

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

ROWS = [("local", 1), ("multiprocess", 1), ("multiprocess", 2), ("ray", 1), ("ray", 2)]


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, default=8, help="collected batches per row (the first is not timed)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the anchor and every row, in turn")
    parser.add_argument("--episodes", type=int, default=10, help="generated demonstrations")
    parser.add_argument("--backends", nargs="+", default=["local", "multiprocess", "ray"],
                        choices=["local", "multiprocess", "ray"])
    parser.add_argument("--envs-per-worker", type=int, metavar="N",
                        help="weak scaling: every worker steps N envs (a batch holds workers x N); "
                             "default: the preset's envs split between the workers")
    parser.add_argument("--out", type=Path, help="also write the header and the table (not the trainer's messages) to this file")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="overrides of the preset, read by both loops (e.g. algo.curriculum=false)")
    return parser.parse_args()


def base_config(dataset: Path, out: Path, batches: int, envs_per_worker: int | None, overrides: list[str] = ()):
    from manipagents.trainers import apply_overrides, get_preset

    envs = [] if envs_per_worker is None else [f"algo.num_envs={envs_per_worker}"]
    config = apply_overrides(get_preset("gail_ppo/low_dim/lift"),
                             [f"dataset={dataset}", f"output_dir={out}", "env=Lift", *envs, *overrides])
    return apply_overrides(config, [
        f"algo.total_frames={batches * config.algo.frames_per_batch}", "eval.every_epochs=0",
        "logging.progress=false", "logging.plot=false", "train.num_threads=1",
    ])


def training_loop(config, source, backend: str, workers: int, envs_per_worker: int | None) -> dict[str, float]:
    """Frames/s and time shares of `train_online` on `backend` with `workers` workers (each with
    `envs_per_worker` envs, or the preset's envs split between them), and the paired collection
    ratios: after every batch an anchor batch of as many frames runs, and each timed batch's ratio
    is the anchor batch's seconds over the batch's collection seconds."""
    from manipagents.trainers import apply_overrides
    from manipagents.trainers.online import train_online

    batches = config.algo.total_frames // config.algo.frames_per_batch
    envs = [] if envs_per_worker is None else [f"algo.num_envs={workers * envs_per_worker}"]
    config = apply_overrides(config, [f"collector.backend={backend}", f"collector.num_workers={workers}",
                                      f"name={backend}-{workers}", *envs])
    config = apply_overrides(config, [f"algo.total_frames={batches * config.algo.frames_per_batch}"])
    anchor = GymnasiumLoop(config, source)
    anchor.batch()  # warm-up, as the training loop's first batch
    pairs = []

    def paired(trainer, epoch: int, metrics) -> None:
        anchor.policy.load_state_dict(trainer.parts.policy.state_dict())  # the weights the next batch collects with
        seconds = anchor.batch()
        if epoch > 1:  # the first batch warms the workers up
            pairs.append(seconds / metrics["time/collect_s"])

    try:
        history = train_online(config, source=source, callbacks=[paired]).history[1:]
    finally:
        anchor.close()
    collect = sum(row["time/collect_s"] for row in history)
    update = sum(row["time/update_s"] for row in history)
    frames = len(history) * config.algo.frames_per_batch
    return {"loop": frames / (collect + update), "collect": frames / collect, "pairs": pairs,
            "collect_share": collect / (collect + update), "update_share": update / (collect + update),
            "update_s": update / len(history)}


def control_pairs(config, source, batches: int, update_seconds: float) -> list[float]:
    """The paired design checked on itself: a second `GymnasiumLoop` in place of the training loop,
    with the same weights, and between its batches an update phase of `update_seconds` (Adam steps
    of a small MLP), as the trainer's updates run between its batches; its ratios should centre on 1."""
    import torch

    ours, anchor = GymnasiumLoop(config, source), GymnasiumLoop(config, source)
    anchor.policy.load_state_dict(ours.policy.state_dict())
    net = torch.nn.Sequential(torch.nn.Linear(64, 256), torch.nn.Tanh(), torch.nn.Linear(256, 1))
    optimizer, x = torch.optim.Adam(net.parameters()), torch.randn(config.algo.frames_per_batch, 64)
    pairs = []
    try:
        ours.batch()  # warm-up
        anchor.batch()
        for _ in range(batches - 1):
            seconds = ours.batch()
            start = time.perf_counter()
            while time.perf_counter() - start < update_seconds:
                optimizer.zero_grad()
                net(x).square().mean().backward()
                optimizer.step()
            pairs.append(anchor.batch() / seconds)
    finally:
        ours.close()
        anchor.close()
    return pairs


class GymnasiumLoop:
    """The anchor: a plain `SyncVectorEnv` loop of `algo.num_envs` envs with the same policy
    network and episode starts as the training env, stepped one batch at a time."""

    def __init__(self, config, source) -> None:
        import gymnasium
        import numpy as np
        import torch
        from tensordict import TensorDict

        from manipagents.envs.curriculum import draw_start
        from manipagents.trainers.offline import build_parts
        from manipagents.trainers.online import _episode_length, _probe_spec, make_curriculum

        algo = self.algo = config.algo
        self.policy = build_parts(config, _probe_spec(config), source, torch.device("cpu")).policy
        curriculum = make_curriculum(config, source)
        clusters = [] if curriculum is None else list(curriculum.clusters.values())
        eps = 1.0 if curriculum is None else curriculum.eps

        class CurriculumStarts(gymnasium.Wrapper):
            """Plain resets (the vector env's autoresets included) start where the training env's do."""

            def __init__(self, env, seed: int) -> None:
                super().__init__(env)
                self.rng = np.random.default_rng(seed)

            def reset(self, *, seed=None, options=None):
                start = draw_start(self.rng, clusters, eps) if options is None else None
                return self.env.reset(seed=seed, options=options if start is None else {"state": start})

        def make(i: int):
            return lambda: CurriculumStarts(gymnasium.make(
                "manipagents/Lift-v0", max_episode_steps=_episode_length(config), reward=algo.reward,
                extra_obs=("privileged",), terminate_on_success=False,
            ), seed=i)

        n = algo.num_envs
        self.envs = gymnasium.vector.SyncVectorEnv([make(i) for i in range(n)])
        self.obs, _ = self.envs.reset(seed=0)
        self.memory = TensorDict({key: spec.zero().expand(n, *spec.shape).clone()  # the recurrent state, zero at the start
                                  for primer in self.policy.make_tensordict_primer().transforms
                                  for key, spec in primer.primers.items()}, [n])
        self.is_init = torch.ones(n, 1, dtype=torch.bool)

    def batch(self) -> float:
        """Step one batch (`algo.window` steps of every env); return its seconds."""
        import numpy as np
        import torch
        from tensordict import TensorDict

        n = self.algo.num_envs
        start = time.perf_counter()
        with torch.no_grad():
            for _ in range(self.algo.window):
                td = TensorDict({("observation", k): torch.from_numpy(np.asarray(v, dtype=np.float32))
                                 for k, v in self.obs.items()}, [n])
                td.update(self.memory)
                td.set("is_init", self.is_init)
                td = self.policy(td)
                self.obs, _, terminated, truncated, _ = self.envs.step(td.get("action").numpy())
                self.is_init = torch.from_numpy(terminated | truncated).unsqueeze(-1)
                self.memory = td.get("next").select(*self.memory.keys())
        return time.perf_counter() - start

    def close(self) -> None:
        self.envs.close()


def spread(pairs: list[float]) -> str:
    """How many paired ratios, and their quartiles."""
    quartiles = statistics.quantiles(pairs, n=4)
    return f"{len(pairs)} batches, quartiles {quartiles[0]:.2f} / {quartiles[1]:.2f} / {quartiles[2]:.2f}"


def gymnasium_loop(config, source, batches: int) -> float:
    """Collected frames/s of `batches` anchor batches (the first untimed), in a fresh `GymnasiumLoop`."""
    anchor = GymnasiumLoop(config, source)
    try:
        anchor.batch()
        seconds = sum(anchor.batch() for _ in range(batches - 1))
    finally:
        anchor.close()
    return (batches - 1) * config.algo.frames_per_batch / seconds


def main() -> None:
    args = parse_args()
    from manipagents.data import load_lerobot
    from manipagents.envs.collect import cached_demonstrations

    lines = header_lines(extra="1 thread per process")
    print("\n".join(lines), flush=True)
    source = load_lerobot(cached_demonstrations("Lift", "ph", args.episodes, seed=0))
    rows = [(b, w) for b, w in ROWS if b in args.backends]
    anchors: list[float] = []
    runs: dict[tuple[str, int], list[dict[str, float]]] = {row: [] for row in rows}
    control: list[float] = []
    with tempfile.TemporaryDirectory() as out:
        config = base_config(source.root, Path(out), args.batches, args.envs_per_worker, args.overrides)
        for _ in range(args.rounds):  # every row between two anchor runs: its ratio is over their mean
            before = gymnasium_loop(config, source, args.batches)
            anchors.append(before)
            for backend, workers in rows:
                result = training_loop(config, source, backend, workers, args.envs_per_worker)
                after = gymnasium_loop(config, source, args.batches)
                anchors.append(after)
                reference = (before + after) / 2
                result["collect_ratio"] = result["collect"] / reference
                result["loop_ratio"] = result["loop"] / reference
                runs[backend, workers].append(result)
                before = after
            first = runs[rows[0]][-1]
            control += control_pairs(config, source, args.batches, first["update_s"])
    median = statistics.median
    results = {row: {key: median(r[key] for r in rounds) for key in rounds[0] if key != "pairs"}
               for row, rounds in runs.items()}
    anchor = median(anchors)
    layout = ("envs split between the workers" if args.envs_per_worker is None
              else f"{args.envs_per_worker} envs per worker, the anchor steps {args.envs_per_worker}")
    table = [
        "",
        f"GAIL + PPO on Lift ({config.algo.num_envs} envs x {config.algo.window} steps per batch, {layout}, "
        f"{config.algo.ppo_updates} PPO + {config.algo.discriminator_updates} discriminator updates per batch, "
        f"{args.batches - 1} timed batches per row and round, {args.rounds} rounds; medians over rounds)",
        f"{'row':34s} {'frames/s':>9s} {'ratio':>6s} {'collect frames/s':>17s} {'ratio':>6s} {'paired':>7s} {'collect':>8s}"
        f" {'update':>7s}  collect ratio per round",
        f"{'gymnasium SyncVectorEnv + policy':34s} {anchor:9.1f} {1.0:6.2f} {anchor:17.1f} {1.0:6.2f} {1.0:7.2f} {1.0:8.0%}"
        f" {0.0:7.0%}  anchor runs' frames/s {min(anchors):.0f}-{max(anchors):.0f}",
    ]
    for (backend, workers), r in results.items():
        per_round = " ".join(f"{run['collect_ratio']:.2f}" for run in runs[backend, workers])
        pairs = [pair for run in runs[backend, workers] for pair in run["pairs"]]
        table.append(
            f"{f'{backend}, {workers} worker' + ('s' if workers > 1 else ''):34s} {r['loop']:9.1f} {r['loop_ratio']:6.2f} "
            f"{r['collect']:17.1f} {r['collect_ratio']:6.2f} {statistics.median(pairs):7.2f} {r['collect_share']:8.0%} "
            f"{r['update_share']:7.0%}  {per_round}"
        )
        table.append(f"{'':34s} paired: {spread(pairs)}, {sum(p >= 0.85 for p in pairs)} of them at 0.85 or more")
    table.append(f"{'control: anchor paired with itself':34s} paired {statistics.median(control):.2f}: {spread(control)} "
                 f"(a second anchor loop in place of the training loop, an update phase as long as the {rows[0][0]} "
                 "row's between its batches)")
    table.append("ratios: over the mean of the two anchor runs around the row; paired: median over every timed batch of "
                 "all rounds of the anchor batch run right after it (its seconds over the batch's collection seconds); "
                 "collect / update: shares of the training loop's wall time")
    for backend in ("multiprocess", "ray"):
        if (backend, 1) in results and (backend, 2) in results:
            one, two = results[backend, 1], results[backend, 2]
            table.append(
                f"scaling efficiency {backend}: loop {two['loop'] / (2 * one['loop']):.2f}, "
                f"collection {two['collect'] / (2 * one['collect']):.2f} (2 workers' rate / 2 x 1 worker's)"
            )
    table.append(f"load average at the end {load_average()}")
    print("\n".join(table))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n".join(lines + table) + "\n")


if __name__ == "__main__":
    main()
