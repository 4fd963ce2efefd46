"""The detector's data set, its metrics, the shipped detector as the env's reward, and the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import mannwhitneyu

from capo_rl.algos.cli import EXIT_USAGE, main
from capo_rl.algos.detector_training import DetectorTrainConfig, auroc, evaluate
from capo_rl.envs.imaging.dataset import VISIBLE_THRESHOLD, DatasetConfig, generate, parse_seeds
from capo_rl.envs.imaging.scoring import SHIPPED_DETECTOR, DetectorScorer, make_scorer
from capo_rl.envs.physics.phantom import HELD_OUT_SEEDS, Phantom
from capo_rl.envs.simulator import UltrasoundSim

SMALL = DatasetConfig(frames_per_phantom=60, image_shape=(128, 128))
PHANTOM = HELD_OUT_SEEDS[7]


@pytest.fixture(scope="module")
def data():
    return generate([PHANTOM], SMALL, seed=3)


def test_generation_is_deterministic_and_labels_are_consistent(data):
    again = generate([PHANTOM], SMALL, seed=3)
    for key in data:
        np.testing.assert_array_equal(data[key], again[key])
    assert not np.array_equal(generate([PHANTOM], SMALL, seed=4)["images"], data["images"])
    present, in_view = data["present"], data["in_view"]
    assert np.all(in_view[present])  # a visible process is in view
    assert np.isnan(data["pixel"][~in_view]).all() and np.isfinite(data["pixel"][in_view]).all()
    assert np.all(data["coupling"][present] >= 0.5) and np.all(data["coupling"][~in_view] == 0)
    h, w = SMALL.image_shape
    assert np.all((data["pixel"][present] >= 0) & (data["pixel"][present] <= [h - 1, w - 1]))
    lo, hi = SMALL.force_range
    pressed = data["force"] > 0  # the others were lifted off the skin
    assert np.all((data["force"][pressed] >= lo) & (data["force"][pressed] <= hi))
    assert present.sum() >= 5 and (~present).sum() >= 5  # both classes represented (6 of 60 present at 68e4605)
    # frames over an interspinous gap are never labelled present
    ph = Phantom(phantom_seed=PHANTOM)
    gaps = np.array([ph.process_level(y) is None for y in data["y"]])
    assert gaps.any() and not present[gaps].any() and not data["visible"][gaps].any()


def test_the_coupling_label_is_the_round_trip_transmission_the_image_was_formed_with(monkeypatch):
    """``BModeImage.transmission`` is already round-trip (the one-way value squared): the label takes it as it is.
    Every frame is re-formed with a round-trip coupling of 0.6 on every scanline (one-way 0.77): a tip in view is
    then coupled (>= 0.5, -6 dB); squaring it again (0.36) would label it absent, as the data set did before."""
    import dataclasses

    from capo_rl.envs.imaging import dataset

    real = dataset.render_frame

    def at_coupling(*args, **kwargs):
        b, centre = real(*args, **kwargs)
        return dataclasses.replace(b, transmission=np.full_like(b.transmission, 0.6)), centre

    monkeypatch.setattr(dataset, "render_frame", at_coupling)
    frames = generate([PHANTOM], DatasetConfig(frames_per_phantom=20, image_shape=(64, 64)), seed=3)
    in_view = frames["in_view"]
    assert in_view.sum() >= 5
    np.testing.assert_allclose(frames["coupling"][in_view], 0.6, rtol=1e-6)
    assert np.all(frames["coupling"][~in_view] == 0)
    np.testing.assert_array_equal(frames["present"], in_view)


def test_visibility_is_a_bounded_physical_grade_and_negatives_of_each_kind_are_drawn(data):
    vis, in_view, visible = data["visibility"], data["in_view"], data["visible"]
    assert np.all((vis >= 0) & (vis <= 1)) and np.all(vis[~in_view] == 0)
    assert np.array_equal(visible, in_view & (data["force"] > 0) & (vis >= VISIBLE_THRESHOLD))
    lifted = data["force"] == 0
    assert lifted.any() and np.all(vis[lifted] == 0) and not visible[lifted].any()
    assert (~in_view & ~lifted).any()  # out of the aperture or over a gap
    # a grade, not a label: visible processes spread over the upper half of the scale
    assert visible.sum() >= 5 and np.ptp(vis[visible]) > 0.1


def test_visibility_rises_with_force_where_the_tissue_is_thick():
    """At L3 (30 mm of tissue) the tip echo needs compression: visibility grows with force (measured 0 -> 0.9)."""
    from capo_rl.envs.imaging.bmode import BModeSimulator
    from capo_rl.envs.imaging.dataset import render_frame, visibility
    from capo_rl.envs.imaging.formation import equilibrium_lens_pose, form_image
    from capo_rl.envs.imaging.scoring import AnalyticScorer
    from capo_rl.envs.physics.tissue import TissueMechanics, calibrate_for_phantom

    ph = Phantom()
    bmode, k, rng = BModeSimulator(ph), calibrate_for_phantom(ph), np.random.default_rng(0)
    x, y = ph.key_location("lumbar_2")
    tip_x, tip_z = (float(v) for v in ph.spinous_process_tip(y))
    grades = []
    for force in (0.5, 2.0, 5.0, 10.0, 20.0):
        depth = float(TissueMechanics(float(ph.tissue_thickness(y)), k).indentation(force))
        centre, R = equilibrium_lens_pose(ph, x, y, depth, through=np.array([tip_x, y, tip_z - force / k]))
        grades.append(visibility(form_image(bmode, centre, R, force, k, rng), AnalyticScorer()))
    assert grades[0] < 0.05 and grades[-1] > 0.8 and np.all(np.diff(grades) > 0), grades
    assert render_frame(ph, bmode, k, x, y, 5.0, rng, lift=0.002)[0].transmission.max() == 0.0


def test_a_labelled_process_is_where_the_image_shows_a_bone_echo(data):
    present = np.nonzero(data["present"] & (data["force"] > 3.0))[0]
    assert present.size >= 3
    for i in present:
        r, c = np.round(data["pixel"][i]).astype(int)
        image = data["images"][i].astype(float)
        echo = image[max(r - 2, 0):r + 3, max(c - 2, 0):c + 3].mean()
        shadow = image[r + 6:r + 14, max(c - 2, 0):c + 3].mean()  # 3-6 mm below the tip: noise only
        assert echo > shadow + 40, (i, echo, shadow)


def test_bad_dataset_arguments_fail_clearly():
    with pytest.raises(ValueError, match="force_range"):
        DatasetConfig(force_range=(5.0, 1.0))
    with pytest.raises(ValueError, match="frames_per_phantom"):
        DatasetConfig(frames_per_phantom=0)
    with pytest.raises(ValueError, match="phantom seeds 'a-b'"):
        parse_seeds("a-b")
    with pytest.raises(ValueError, match="overlap"):
        DetectorTrainConfig(train_phantoms=(0, 1), val_phantoms=(1,))


def test_auroc_agrees_with_the_mann_whitney_statistic():
    rng = np.random.default_rng(0)
    scores = np.round(rng.normal(size=300), 1)  # with ties
    labels = rng.random(300) < 0.4
    scores[labels] += 0.7
    pos, neg = scores[labels], scores[~labels]
    expected = mannwhitneyu(pos, neg).statistic / (pos.size * neg.size)
    assert auroc(scores, labels) == pytest.approx(expected, abs=1e-12)
    with pytest.raises(ValueError, match="both classes"):
        auroc(np.ones(3), np.ones(3, bool))


def test_the_shipped_detector_finds_processes_on_held_out_phantoms():
    """Acceptance: AUROC >= 0.95, visible process vs none in view, on phantoms no training saw (measured 0.997)."""
    scorer = DetectorScorer()
    assert scorer.checkpoint == SHIPPED_DETECTOR and SHIPPED_DETECTOR.stat().st_size < 5e6
    assert not set(scorer.meta["config"]["train_phantoms"]) & set(HELD_OUT_SEEDS)
    assert not set(scorer.meta["config"]["val_phantoms"]) & set(HELD_OUT_SEEDS)
    held_out = generate(HELD_OUT_SEEDS, DatasetConfig(frames_per_phantom=25), seed=11)
    metrics = evaluate(scorer.model, held_out)
    print("shipped detector on the held-out phantoms:", {k: round(v, 3) for k, v in metrics.items() if isinstance(v, float)})
    assert metrics["auroc"] >= 0.95 and metrics["median_error_mm"] < 1.0
    assert metrics["confidence_absent_p95"] < 0.2 and metrics["visibility_mae"] < 0.15


def test_detector_reward_rises_with_force_at_a_lumbar_key_location():
    sim = UltrasoundSim(seed=0)
    scorer = make_scorer("detector")
    p_c = {}
    for force in (0.5, 5.0):
        sim.reset(location="lumbar_2", force=0.5, seed=0)
        frames = [sim.step(force) for _ in range(35)][-5:]
        p_c[force] = float(np.mean([scorer.score(f.bmode) for f in frames]))
    assert p_c[5.0] > p_c[0.5] + 0.3, p_c


def test_cli_train_detector_refuses_bad_input(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("results")
    assert main(["train-detector", "--out", str(tmp_path), "--epochs", "1"]) == EXIT_USAGE
    assert "not empty" in capsys.readouterr().err
    assert (tmp_path / "keep.txt").read_text() == "results"  # nothing overwritten
    assert main(["train-detector", "--out", str(tmp_path / "new"), "--train-phantoms", "x"]) == EXIT_USAGE
    assert "phantom seeds 'x'" in capsys.readouterr().err
    missing = str(tmp_path / "none.pt")
    assert main(["train-detector", "--out", str(tmp_path / "new"), "--init-from", missing]) == EXIT_USAGE
    assert f"detector checkpoint {missing!r} does not exist" in capsys.readouterr().err
    assert main(["train-detector", "--out", str(tmp_path / "new"), "--lr", "0"]) == EXIT_USAGE
    assert "lr=0.0 must be a positive finite number" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()  # no folder for a run that never started


def test_fine_tuning_starts_from_the_checkpoints_weights_and_refuses_another_size(tmp_path):
    import torch

    from capo_rl.algos.detector_training import initial_detector, train_detector
    from capo_rl.envs.imaging.detector import load_detector, make_detector, save_checkpoint

    shipped, _ = load_detector(SHIPPED_DETECTOR)
    start = initial_detector(DetectorTrainConfig(init_from=str(SHIPPED_DETECTOR)))
    assert start.training
    for (name, a), (_, b) in zip(shipped.state_dict().items(), start.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    fresh = make_detector("small").state_dict()
    assert any(not torch.equal(fresh[k], v) for k, v in start.state_dict().items() if v.is_floating_point())
    paper = tmp_path / "paper.pt"
    save_checkpoint(paper, make_detector("paper"), {})
    with pytest.raises(ValueError, match="not of size='small'"):
        train_detector(DetectorTrainConfig(init_from=str(paper)), tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
