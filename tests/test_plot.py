"""xvla_jax.plot: curve panels, prompt maps (t-SNE + cosine), chunk plots and the HTML page, on known inputs."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

pytest.importorskip("matplotlib")
pytest.importorskip("sklearn")

from training_fixtures import train_config

from xvla_jax import plot, train

PNG = b"\x89PNG\r\n\x1a\n"


def _is_png(path: str) -> bool:
    with open(path, "rb") as f:
        return f.read(8) == PNG and os.path.getsize(path) > 2000


def test_curves_group_the_metrics_and_skip_a_torn_last_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    with open(path, "w") as f:
        f.writelines(
            json.dumps(
                {
                    "step": s,
                    "train/loss": 2.0 / (s + 1),
                    "train/loss_pos": 1.0 / (s + 1),
                    "train/lr/vlm": 1e-4,
                    "train/lr/core": 1e-3,
                    "train/grad_norm": 3.0,
                }
            )
            + "\n"
            for s in range(0, 50, 10)
        )
        f.write(json.dumps({"step": 40, "eval/l1/synth_quat": 0.3, "eval/l1/mean": 0.3}) + "\n")
        f.write('{"step": 50, "train/lo')  # torn last line (crash mid-write) is skipped
    rows = plot.read_metrics(str(path))
    assert len(rows) == 6
    groups = plot.plot_curves(rows, str(tmp_path / "c.png"))
    assert groups == {
        "loss": ["train/loss", "train/loss_pos"],
        "learning rate": ["train/lr/core", "train/lr/vlm"],
        "norms": ["train/grad_norm"],
        "eval l1 (sampled chunks)": ["eval/l1/mean", "eval/l1/synth_quat"],
    }
    assert _is_png(tmp_path / "c.png")


def test_prompt_maps_near_copies_are_close(tmp_path):
    rng = np.random.default_rng(0)
    table = rng.normal(size=(4, 6, 16))
    table[2] = table[0] + 0.01 * rng.normal(size=(6, 16))  # domain 2 is a near copy of domain 0
    names = {"a": 0, "b": 1, "a_copy": 2}  # row 3 untrained: not drawn
    res = plot.prompt_maps(table, names, str(tmp_path / "t.png"), str(tmp_path / "c.png"))
    assert res["names"] == ["a", "b", "a_copy"] and res["xy"].shape == (18, 2)
    cos = res["cosine"]
    np.testing.assert_allclose(np.diag(cos), 1.0, atol=1e-9)
    assert cos[0, 2] > 0.99 and abs(cos[0, 1]) < 0.5
    xy, lab = res["xy"], res["labels"]
    near = np.linalg.norm(xy[lab == 0] - xy[lab == 2], axis=1).mean()  # token i of a vs token i of its copy
    far = np.linalg.norm(xy[lab == 0] - xy[lab == 1], axis=1).mean()
    assert near < far / 2
    assert _is_png(tmp_path / "t.png") and _is_png(tmp_path / "c.png")


def test_chunk_plot_picks_moving_dims_and_reports_l1_and_spread(tmp_path):
    rng = np.random.default_rng(1)
    truth = np.zeros((2, 30, 20))
    truth[..., 0] = np.linspace(0, 1, 30)
    truth[..., 9] = 1.0  # constant gripper: not "moving", left out
    mask = np.ones((2, 30, 20), bool)
    assert plot.pick_dims(truth, mask, 10) == [0]
    truth[..., 1] = np.linspace(0, -1, 30)
    dims = plot.pick_dims(truth, mask, 10)
    assert dims == [0, 1]
    preds = truth[None] + 0.1 + 0.05 * rng.normal(size=(4, 2, 30, 20))
    nums = plot.plot_chunks(truth, preds, dims, plot.EE6D_NAMES, str(tmp_path / "k.png"), "synth")
    np.testing.assert_allclose(nums["l1"], 0.1, atol=0.02)
    np.testing.assert_allclose(nums["spread"], 0.05 * np.sqrt(3 / 4) * 0.92, atol=0.015)
    assert _is_png(tmp_path / "k.png")
    assert plot.action_dim_names("auto", 3) == ["a0", "a1", "a2"]


def test_page_lists_sections_and_registered_outputs(tmp_path):
    wd = tmp_path / "wd"
    os.makedirs(wd / "plots")
    (wd / "eval_step100.json").write_text("{}")
    plot.register(str(wd), str(wd / "sim_video.mp4"), "sim eval <rollout>")
    plot.register(str(wd), str(wd / "sim_video.mp4"), "sim eval rollout")  # re-registering replaces
    page = plot.write_page(
        str(wd / "plots"), "run", [("Curves", ["curves.png"], "note & more")], plot._other_outputs(str(wd))
    )
    with open(page) as f:
        text = f.read()
    assert '<img src="curves.png"' in text and "note &amp; more" in text
    assert text.count("sim_video.mp4") == 1 and '<a href="../sim_video.mp4">sim eval rollout</a>' in text
    assert '<a href="../eval_step100.json">eval_step100.json</a>' in text


@pytest.mark.slow
def test_plot_cli_writes_curves_prompt_maps_and_the_page_for_a_trained_run(tmp_path):
    wd = str(tmp_path / "run")
    train.main(train_config(), wd)
    out = plot.main(["--workdir", wd])
    assert {"curves.png", "prompts_tsne.png", "prompts_cosine.png", "index.html"} <= set(os.listdir(out["out"]))
    assert len(out["prompt_cosine"]["names"]) == 4


def test_cli_without_checkpoint_shows_curves_and_sim_gifs(tmp_path):
    wd = tmp_path / "wd"
    os.makedirs(wd / "sim_eval" / "step_40")
    (wd / "sim_eval" / "step_40" / "reach_seed0_success.gif").write_bytes(b"GIF89a")
    (wd / "metrics.jsonl").write_text(
        "".join(json.dumps({"step": s, "train/loss": 1.0 / (s + 1)}) + "\n" for s in range(3))
    )
    out = plot.main(["--workdir", str(wd)])
    with open(out["page"]) as f:
        text = f.read()
    assert '<img src="curves.png"' in text and '<img src="../sim_eval/step_40/reach_seed0_success.gif"' in text
    assert "chunks" not in out and "prompt_cosine" not in out  # no checkpoint: no model pictures
    with pytest.raises(FileNotFoundError, match="neither metrics.jsonl nor a checkpoint"):
        plot.main(["--workdir", str(tmp_path / "empty")])
