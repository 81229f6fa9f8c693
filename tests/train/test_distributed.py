"""Two CPU processes under torchrun (gloo) train like one process on the same global batch."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import torch
from safetensors.torch import load_file

from wamcore.train.loop import train
from wamcore.train.stages import Stage2Runner

SCRIPT = textwrap.dedent("""
    import json, os, sys
    from safetensors.torch import save_file
    from wamcore.train.config import RunConfig
    from wamcore.train.loop import train
    from wamcore.train.stages import Stage2Runner
    run = RunConfig.model_validate(json.load(open(sys.argv[1])))
    result = train(run, Stage2Runner(), progress=False)
    rank = os.environ["RANK"]
    state = {k: v.detach().clone().contiguous() for k, v in result.model.state_dict().items()}
    save_file(state, os.path.join(sys.argv[2], f"rank{rank}.safetensors"))
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_ranks_match_each_other_and_one_process(synthetic_dataset, run_factory, tmp_path):
    # eps >> |g| makes AdamW's update linear in the gradient, so the comparison sees gradient
    # differences instead of sign flips of near-zero gradients (which plain Adam amplifies)
    optim = {"eps": 1.0, "lr_backbone": 1e-2, "lr_expert": 1e-2, "lr_world": 1e-2, "lr_mapper": 1e-2}
    steps = {"steps": 2, "batch_size": 4, "checkpoint_every": 2, "optim": optim}
    ddp_run = run_factory(synthetic_dataset, tmp_path / "ddp", stage2=steps)
    cfg = tmp_path / "run.json"
    cfg.write_text(json.dumps(ddp_run.model_dump(mode="json")))
    (tmp_path / "script.py").write_text(SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
         "--master_port", str(_free_port()), str(tmp_path / "script.py"), str(cfg), str(tmp_path)],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    r0, r1 = load_file(str(tmp_path / "rank0.safetensors")), load_file(str(tmp_path / "rank1.safetensors"))
    assert r0.keys() == r1.keys()
    for k in r0:
        assert torch.equal(r0[k], r1[k]), f"ranks disagree on {k}"

    single = train(run_factory(synthetic_dataset, tmp_path / "single", stage2=steps), Stage2Runner(), progress=False)
    ref = single.model.state_dict()
    init = train(run_factory(synthetic_dataset, tmp_path / "init", stage2={**steps, "steps": 1}), Stage2Runner(),
                 progress=False, stop_after=0).model.state_dict()
    moved = 0.0
    for k, v in ref.items():
        torch.testing.assert_close(r0[k], v, rtol=0, atol=1e-6, msg=lambda m, k=k: f"{k}: {m}")
        moved = max(moved, float((v.float() - init[k].float()).abs().max()))
    assert moved > 1e-3  # training moved the parameters far more than the tolerance
    # the two runs really trained (a frozen model would match trivially)
    metrics = [json.loads(x) for x in (tmp_path / "ddp" / "stage2" / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in metrics] == [1, 2] and all(m["grad_norm"] > 0 for m in metrics)
