"""Training throughput of the ``cpu`` preset: samples per second, per stage, data and model apart.

For each stage it times (after one warm-up step):
  data, decode per sample   the window dataset reading frames through the video decoder (the old path)
  data, decoded cache       the same samples from the memory-mapped frame cache (built once, timed apart)
  data, cache + N workers   the cached path through DataLoader worker processes
  model step                loss, backward and AdamW step on a batch already in memory
  end to end                ``train()`` with the cache and N workers (what the recipe runs)

    python benchmarks/learn_throughput.py --dataset DATASET --steps 20
The machine's load average is printed beside the table: the CPU is shared, so rerun on a quiet one.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def _rate(fn, n: int, batch: int) -> float:
    fn()  # warm-up
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return n * batch / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True, help="a recorded LeRobot dataset (wamcore record)")
    ap.add_argument("--steps", type=int, default=10, help="timed batches per row")
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers of the worker rows")
    ap.add_argument("--backbone", default="qwen3vl")
    ap.add_argument("--stages", default="stage1,stage2")
    ap.add_argument("--allocator", choices=["keep", "default"], default="keep",
                    help="keep: glibc keeps freed buffers (what train() sets on CPU); default: glibc's "
                         "own thresholds (the 'before' of wamcore.train.allocator)")
    args = ap.parse_args()
    if args.allocator == "keep":
        from wamcore.train.allocator import keep_freed_memory

        print("allocator:", keep_freed_memory())
    else:  # train() would set it: keep the default for the whole benchmark
        import wamcore.train.allocator as alloc

        alloc._done = {"applied": False, "reason": "--allocator default"}

    import torch

    from wamcore.train.loop import StepNoise, _LossModule, step_batches, train
    from wamcore.learn.recipe import RecipeSize, run_config
    from wamcore.train.stages import Stage1Runner, Stage2Runner

    torch.manual_seed(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        size = RecipeSize(val_episodes=0, num_workers=args.workers, stage1_steps=args.steps + 1,
                          stage2_steps=args.steps + 1, checkpoint_every=10**6)
        run = run_config(out, size, args.backbone)
        data = run.data.model_copy(update={"dataset": str(Path(args.dataset).resolve())})
        for stage in args.stages.split(","):
            spec = run.stage(stage)
            bsz = spec.batch_size
            runner_cls = Stage1Runner if stage == "stage1" else Stage2Runner
            uncached = run.model_copy(update={"data": data.model_copy(update={"frame_cache": None})})
            if stage == "stage2":  # stage 2 starts from a stage-1 checkpoint; timing needs none
                free = spec.model_copy(update={"init_from": None, "allow_random_teacher": True})
                uncached = uncached.model_copy(update={"stage2": free})
            runner = runner_cls()
            model = runner.build(uncached, uncached.stage(stage))
            ds, _ = runner.datasets(uncached)
            from wamcore.data.windows import collate

            def sample_batch(d, k=[0]):
                k[0] += 1
                return collate([d[(k[0] * 7919 + j * 104729) % len(d)] for j in range(bsz)])

            rows.append((stage, "data, decode per sample", _rate(lambda: sample_batch(ds), args.steps, bsz)))
            cached = uncached.model_copy(update={"data": data})
            t = time.perf_counter()
            runner_c = runner_cls()
            runner_c.build(cached, cached.stage(stage))
            build_s = time.perf_counter() - t
            ds_c, _ = runner_c.datasets(cached)
            rows.append((stage, f"data, decoded cache (build incl. first decode {build_s:.1f} s)",
                         _rate(lambda: sample_batch(ds_c), args.steps, bsz)))
            it = step_batches(ds_c, range(args.steps * 4 + 1), spec, 0, bsz, args.workers)
            rows.append((stage, f"data, cache + {args.workers} workers", _rate(lambda: next(it), args.steps, bsz)))
            batch = sample_batch(ds_c)
            wrapped = _LossModule(model, runner)
            params = [p for g in runner.optimizer_groups(model, spec) for p in g["params"]]
            opt = torch.optim.AdamW(params, lr=1e-4)
            model.train()

            def model_step(s=[0]):
                s[0] += 1
                losses = wrapped(batch, StepNoise(0, s[0], bsz, 0, bsz, torch.device("cpu")))
                losses["loss"].backward()
                opt.step()
                opt.zero_grad(set_to_none=True)

            rows.append((stage, "model step (batch in memory)", _rate(model_step, args.steps, bsz)))
            e2e = cached.model_copy(update={stage: cached.stage(stage).model_copy(
                update={"output_dir": str(out / f"e2e_{stage}")})})
            res = train(e2e, runner_cls(), progress=False)
            secs = res.last_metrics["seconds"]
            rows.append((stage, f"end to end, train() ({spec.steps} steps, cache + {args.workers} workers)",
                         spec.steps * bsz / secs))
            for row in rows[-6:]:
                print("row", row, os.getloadavg(), flush=True)
    print(f"\nload average before/after: {os.getloadavg()}  (2 CPU cores, shared)")
    print("| stage | path | samples/s |\n|---|---|---|")
    for stage, path, r in rows:
        print(f"| {stage} | {path} | {r:.1f} |")


if __name__ == "__main__":
    main()
