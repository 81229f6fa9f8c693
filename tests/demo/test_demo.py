"""The main job at CI size: every stage runs for real, and the report holds every artefact."""

import json

import av
import pytest

from wamcore.cli.main import main


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["demo", "--size", "ci", "--out", str(out)]) == 0
    return out, buf.getvalue()


def test_report_holds_every_artefact(demo):
    out, printed = demo
    report = out / "report"
    for name in ("config.json", "stage1_metrics.jsonl", "stage2_metrics.jsonl", "losses.png", "eval_summary.md",
                 "rollout.mp4", "features_pca.png", "verify.txt", "demo.json", "stage1_health.json",
                 "stage2_health.json"):
        path = report / name
        assert path.is_file() and path.stat().st_size > 0, name
        assert str(path) in printed or name == "stage1_metrics.jsonl", name
    for png in ("losses.png", "features_pca.png"):
        assert (report / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    config = json.loads((report / "config.json").read_text())
    assert config["policy"]["backbone"]["adapter"] == "qwen35"
    metrics = [json.loads(x) for x in (report / "stage2_metrics.jsonl").read_text().splitlines()]
    assert metrics[-1]["step"] == config["stage2"]["steps"]
    assert "| libero_object |" in (report / "eval_summary.md").read_text()
    with av.open(str(report / "rollout.mp4")) as video:
        frames = list(video.decode(video=0))
    assert frames and frames[0].width == 2 * frames[0].height  # both views side by side
    facts = json.loads((report / "demo.json").read_text())
    assert facts["verify_ok"] and facts["episodes_recorded"] >= 2
    assert {"active_dims", "kl_per_dim", "future_error", "probe_r2"} <= set(facts["stage1_health"])
    assert {"mapper_r2", "mapper_cosine", "subgoal_error"} <= set(facts["stage2_health"])
    expect = (report / "README.md").read_text()
    pooled = facts["eval"]
    assert f"Closed-loop success: {pooled['successes']} / {pooled['episodes']}." in expect
    assert f"stage 2 for {config['stage2']['steps']} steps" in expect and "cannot show: a policy that works" in expect
    assert str(report / "README.md") in printed
    assert "stage-1 health @ step" in expect and "stage-2 health @ step" in expect
    assert facts["backbone_family"]["backbone_class"] == "Qwen3_5Model"
    assert "Backbone: `qwen35` (Qwen3_5Model, hidden size 1024, from wamcore-qwen35" in expect


@pytest.mark.parametrize("name,cls", [("qwen3vl", "Qwen3VLModel"), ("minicpmv", "MiniCPMV4_6Model"),
                                      ("qwen35", "Qwen3_5Model")])
def test_the_report_names_each_family(name, cls):
    from wamcore.demo.run import SIZES, backbone_family, expectations

    fam = backbone_family(name)
    assert fam["backbone_class"] == cls and fam["distribution"] == f"wamcore-{name}"
    text = expectations(SIZES["ci"], {"flow": 0.5}, {"successes": 0, "episodes": 2}, family=fam)
    assert f"Backbone: `{name}` ({cls}, hidden size {fam['hidden_size']}, from wamcore-{name}" in text


def test_exported_policy_passes_verify(demo):
    out, _ = demo
    checkpoint = sorted((out / "stage2" / "checkpoints").iterdir())[-1]
    assert main(["verify", str(checkpoint), str(out / "export")]) == 0


def test_dataset_is_a_lerobot_v3_dataset_of_successful_expert_episodes(demo):
    from wamcore.data.lerobot import LeRobotDataset

    ds = LeRobotDataset(out_dataset := demo[0] / "dataset")
    info = json.loads((out_dataset / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert all(ep.get("success", True) for ep in ds.episodes)
    assert set(ds.camera_keys) == {"observation.images.image", "observation.images.wrist_image"}


def test_the_report_points_to_a_readme_section_that_exists_and_claims_what_was_measured():
    from pathlib import Path

    from wamcore.demo.run import LEARN_SECTION, SIZES, expectations

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    headings = [ln[3:] for ln in readme.splitlines() if ln.startswith("## ")]
    assert LEARN_SECTION in headings
    assert not [h for h in headings if "works" in h.lower()]  # a title says what was measured, not a hope
    text = expectations(SIZES["ci"], {"flow": 0.9}, {"successes": 0, "episodes": 4})
    assert f'"{LEARN_SECTION}"' in text and "trained to succeed" not in text
