"""OPTIONAL: our Joint-beta-cVAE against the released implementation, agents/s of a training step.

The release (github apratimbhattacharyya18/jbcvae, not part of this project: fetch or clone it
yourself and pass its path; a bare git dir is unpacked to a temporary folder) trains with
``main.py``: batches of 64 Euro-PVI windows from its own loader (``data/trajectories.py``: windows
at stride 1 of the agents present over the whole 3.5 s), ``JointBetaCVAE(input_dim_x=4,
output_dim_y=5, embedding_dim=32, hidden_dim=128, noise_dim=32, num_layers=1, classes=True)``,
loss ``mean(nll + 0.1 kl)``, Adam (lr 1e-3) with ``ExponentialLR(0.9999)`` stepped per batch.  It
calls ``.cuda()`` everywhere: the worker process that runs it makes ``Tensor.cuda`` /
``Module.cuda`` the identity (a shim in this script; nothing of the release is changed or copied).
This script times that step (the same calls as main.py's loop body) on CPU (wall and process
CPU seconds), and our
``jbcvae_pppv`` training step (``bench/train_throughput.py``'s worker, this tree) on the same data
set, in turns, at the same thread count:

    agents/s = agent rows per batch / seconds per step    (windows/s likewise)

Data: ``bench_data.crowded_europvi`` (SIMULATED Euro-PVI-format folder, 28-36 pedestrians and 1-4
bicyclists per sequence, about 29 agents per window); the release's loader reads the first
``--release-sequences`` sequences of its ``train.json`` (its pure-Python loader needs minutes for
the whole folder), ours the train split of the whole folder.

    .venv/bin/python bench/jbcvae_release.py /path/to/jbcvae [--steps 5 --rounds 2 --threads 2]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
MARK = "@@release "


def release_worker(code: str, data: str, n_seq: int, batch_size: int, threads: int) -> None:
    """Runs inside its own process: the release's model and loader with the CUDA shim."""
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    torch.Tensor.cuda = lambda self, *a, **k: self  # the shim: CPU instead of CUDA
    torch.nn.Module.cuda = lambda self, *a, **k: self
    sys.path.insert(0, code)
    from data.trajectories import TrajectoryDataset, seq_collate
    from modules.model import JointBetaCVAE

    full = json.loads((Path(data) / "train.json").read_text())
    keep = list(full["seq_ts_dict"])[:n_seq]
    sub = {"seq_ts_dict": {k: full["seq_ts_dict"][k] for k in keep}, "ts_anno_dict": full["ts_anno_dict"]}
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "train.json").write_text(json.dumps(sub))
        t0 = time.perf_counter()
        dset = TrajectoryDataset(data_root=tmp, train=True)
        build_s = time.perf_counter() - t0
    loader = torch.utils.data.DataLoader(dset, batch_size=batch_size, shuffle=True, num_workers=0, collate_fn=seq_collate,
                                         generator=torch.Generator().manual_seed(0))
    torch.manual_seed(0)
    model = JointBetaCVAE(input_dim_x=4, output_dim_y=5, embedding_dim=32, hidden_dim=128, noise_dim=32, num_layers=1,
                          classes=True).cuda()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=0.9999)
    beta = 0.1
    batches = iter(())

    def next_batch():
        nonlocal batches
        try:
            return next(batches)
        except StopIteration:
            batches = iter(loader)
            return next(batches)

    def step(data) -> None:  # main.py's loop body
        opt.zero_grad()
        obs, fut, classes = data[0].float().cuda(), data[1].float().cuda(), data[2].float().cuda()
        nll, kl, _ = model(x=obs[:, 1:, :, :], y=fut[:, 1, :, :], x_last=obs[:, 0, -1, :], loss_mask=data[3],
                           classes=classes, seq_start_end=data[-1], timesteps=fut.size(2), train=True)
        loss = torch.mean(nll + beta * kl)
        loss.backward()
        opt.step()
        sched.step()

    step(next_batch())  # warm-up
    print(MARK + json.dumps({"ready": True, "windows": len(dset), "build_s": build_s}), flush=True)
    for line in sys.stdin:
        k = int(json.loads(line)["steps"])
        bs = [next_batch() for _ in range(k)]
        t0, c0 = time.perf_counter(), time.process_time()
        for b in bs:
            step(b)
        dt = (time.perf_counter() - t0) / k
        cpu = (time.process_time() - c0) / k
        rows = float(np.mean([b[0].shape[0] for b in bs]))
        wins = float(np.mean([b[-1].shape[0] for b in bs]))
        print(MARK + json.dumps({"s_step": dt, "cpu_s_step": cpu, "agents_s": rows / dt, "win_s": wins / dt, "rows": rows, "windows": wins}),
              flush=True)


def release_code(path: Path) -> Path:
    """A folder with the release's files: ``path`` itself, or a bare git dir unpacked."""
    if (path / "modules" / "model.py").exists():
        return path
    out = Path(tempfile.mkdtemp(prefix="jbcvae-release-"))
    archive = subprocess.run(["git", "--git-dir", str(path), "archive", "HEAD"], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive.stdout, check=True)
    if not (out / "modules" / "model.py").exists():
        raise SystemExit(f"{path}: no modules/model.py (not a jbcvae checkout)")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("release", nargs="?", help="path of the released jbcvae code (checkout or git dir)")
    ap.add_argument("--release-worker", nargs=2, metavar=("CODE", "DATA"), help=argparse.SUPPRESS)
    ap.add_argument("--release-sequences", type=int, default=16, help="sequences of train.json the release loads")
    ap.add_argument("--run", default="jbcvae_pppv", help="our run (P-P + P-V: the release models the ego too)")
    ap.add_argument("--steps", type=int, default=3, help="timed steps per round and side")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=64, help="windows per batch (main.py: 64)")
    ap.add_argument("--data-dir", default=None)
    args = ap.parse_args()
    if args.release_worker:
        release_worker(*args.release_worker, args.release_sequences, args.batch_size, args.threads)
        return
    if not args.release:
        ap.error("give the path of the released jbcvae code (this comparison is optional)")
    sys.path.insert(0, str(HERE))
    import bench_data
    from train_throughput import WorkerProcess, load_avg, tree_worker

    folder = bench_data.crowded_europvi(bench_data.data_dir(args.data_dir))
    code = release_code(Path(args.release))
    env = dict(os.environ)
    rel = WorkerProcess("release", [sys.executable, str(Path(__file__).resolve()), "--release-worker", str(code),
                                    str(folder / "raw"), "--release-sequences", str(args.release_sequences),
                                    "--batch-size", str(args.batch_size), "--threads", str(args.threads)], REPO, env, MARK)
    ours = tree_worker("ours", REPO, {})
    print(f"data: {folder} (simulated, crowded); release: {code} ({rel.first['windows']} windows from "
          f"{args.release_sequences} sequences, loader {rel.first['build_s']:.0f} s); ours: run {args.run}")
    print(f"torch threads {args.threads}, batch {args.batch_size} windows; load average at start {load_avg()}")
    print(f"{'round':<6}{'side':<9}{'s/step':>8}{'cpu s':>8}{'agents/s':>10}{'agents/cpu s':>13}{'win/s':>8}"
          f"{'agents/batch':>13}{'load':>6}")
    sums = {"release": [], "ours": []}
    cpu_rate = {"release": [], "ours": []}
    for r in range(args.rounds):
        order = (("release", rel), ("ours", ours)) if r % 2 == 0 else (("ours", ours), ("release", rel))
        for name, proc in order:
            if name == "release":
                out = proc.ask({"steps": args.steps})
            else:
                out = proc.ask({"root": str(folder / "processed"), "run": args.run, "threads": args.threads,
                                "steps": args.steps, "val_batches": 1, "warmup_windows": 8, "bev_channels": 4})
                if "error" in out:
                    raise SystemExit(f"ours: {out['error']}")
            sums[name].append(out["agents_s"])
            cpu_rate[name].append(out["rows"] / out["cpu_s_step"])
            print(f"{r:<6}{name:<9}{out['s_step']:>8.3f}{out['cpu_s_step']:>8.3f}{out['agents_s']:>10.0f}"
                  f"{cpu_rate[name][-1]:>13.0f}{out['win_s']:>8.1f}{out['rows']:>13.0f}{load_avg():>6}", flush=True)
    a_rel = sum(sums["release"]) / len(sums["release"])
    a_ours = sum(sums["ours"]) / len(sums["ours"])
    print(f"mean agents/s: release {a_rel:.0f}, ours {a_ours:.0f}: ours / release = {a_ours / a_rel:.2f}x "
          f"(load average at end {load_avg()}; machine shared: compare within this run only)")
    c_rel, c_ours = (sum(v) / len(v) for v in (cpu_rate["release"], cpu_rate["ours"]))
    print(f"agents per CPU second (all threads): release {c_rel:.0f}, ours {c_ours:.0f}: {c_ours / c_rel:.2f}x")
    rel.close()
    ours.close()


if __name__ == "__main__":
    main()
