"""`experiments.figures` and `paco figures`: each figure drawn from small real inputs, and what they show.

Fast tests: the heatmap from a fixture `cells.csv` (its cells equal the CSV's rates, computed here by hand);
the CSV's errors name the line and field; the shield figure from a real `shield_step` scan whose candidates
go outside the box, break the margin and charge the tank (the figure's rebuild of the candidate reproduces
every applied schedule); the contact figure from fixture wrench records; the visual panel from real frames
of the insertion scene; `paco figures` on an empty results folder skips every figure and says why. The
slow test runs a tiny controllers sweep and then `paco figures` end to end on it.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

from experiments import figures

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def assert_png(path: Path):
    data = Path(path).read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 2000, f"{path} is not a non-empty PNG"
    assert Path(path).with_suffix(".pdf").stat().st_size > 1000


# ------------------------------------------------------------------------------------------------ heatmap

FIXTURE_ROWS = [  # mode, family, difficulty, trials, task, safe, valid
    ("oracle", "binding", "easy", 16, 16, 16, 16),
    ("oracle", "binding", "hard", 16, 12, 15, 16),
    ("oracle", "material", "easy", 16, 14, 16, 16),
    ("oracle", "material", "hard", 16, 9, 16, 16),
    ("live-lv", "binding", "easy", 16, 15, 16, 15),
    ("live-lv", "binding", "hard", 16, 8, 14, 11),
    ("live-lv", "material", "easy", 16, 10, 16, 16),
    # ("live-lv", "material", "hard") is absent: drawn as n/a
    ("shuffled-l", "binding", "hard", 16, 0, 16, 0),
    ("shuffled-l", "binding", "easy", 8, 1, 8, 0),
    ("shuffled-l", "material", "easy", 16, 3, 16, 2),
    ("shuffled-l", "material", "hard", 16, 0, 16, 0),
]


def write_cells(path: Path, rows=FIXTURE_ROWS):
    with path.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(figures.CELL_COLUMNS)
        writer.writerows(rows)
    return path


def test_heatmap_cells_equal_the_csv_rates(tmp_path):
    cells = figures.read_cells(write_cells(tmp_path / "cells.csv"))
    assert cells.modes == ("oracle", "live-lv", "shuffled-l")  # the CSV's order
    assert cells.difficulties == ("easy", "hard")
    drawn = figures.draw_heatmap(cells, tmp_path / "heat")
    assert_png(drawn.paths[0])
    stratified, by_family = drawn.values["stratified"], drawn.values["family"]
    # By hand from the rows: each drawn cell is task / trials of its row; a family cell sums over difficulties.
    for mode, family, difficulty, trials, task, _, _ in FIXTURE_ROWS:
        row = cells.families.index(family) * len(cells.difficulties) + cells.difficulties.index(difficulty)
        assert stratified[row, cells.modes.index(mode)] == pytest.approx(task / trials)
    assert np.isnan(stratified[1 * 2 + 1, 1])  # live-lv, material, hard: no row
    assert by_family[0, 2] == pytest.approx((1 + 0) / (8 + 16))  # shuffled-l, binding
    assert by_family[1, 1] == pytest.approx(10 / 16)  # live-lv, material: only the easy row exists
    assert by_family[0, 0] == pytest.approx(28 / 32)


@pytest.mark.parametrize("rows, message", [
    ([("oracle", "binding", "easy", 16, 17, 16, 16)], r"line 2: task must be <= trials = 16, got 17"),
    ([("oracle", "binding", "easy", 16, "x", 16, 16)], r"line 2: task must be an integer count, got 'x'"),
    ([("oracle", "binding", "easy", 0, 0, 0, 0)], r"line 2: trials must be >= 1"),
    ([("oracle", "binding", "easy", 4, 1, 1, 1)] * 2, r"line 3: the cell \(oracle, binding, easy\) repeats line 2"),
])
def test_bad_cells_name_the_line_and_field(tmp_path, rows, message):
    with pytest.raises(ValueError, match=message):
        figures.read_cells(write_cells(tmp_path / "cells.csv", rows))


def test_cells_without_a_column_are_refused(tmp_path):
    path = tmp_path / "cells.csv"
    path.write_text("mode,family,difficulty,trials,task\noracle,binding,easy,1,1\n")
    with pytest.raises(ValueError, match=r"missing columns \['safe', 'valid'\]"):
        figures.read_cells(path)


def test_paco_figures_on_an_empty_folder_skips_each_figure_with_its_reason(tmp_path, capsys):
    from experiments.cli import main

    assert main(["figures", "--out", str(tmp_path), "--only", "heatmap"]) == 0
    out = capsys.readouterr().out
    assert "skipped heatmap:" in out and "table2/cells.csv does not exist" in out
    results = figures.draw_all(tmp_path, only=("shield", "contact", "visual"), log=lambda line: None)
    assert [(r.name, type(r).__name__) for r in results] == [("shield", "Skipped"), ("contact", "Skipped"),
                                                             ("visual", "Skipped")]
    assert all("holds no controllers sweep" in r.reason for r in results)
    write_cells(tmp_path / "table2.csv")  # wrong place: still skipped
    (tmp_path / "table2").mkdir()
    write_cells(tmp_path / "table2" / "cells.csv")
    assert main(["figures", "--out", str(tmp_path), "--only", "heatmap"]) == 0
    assert "drew heatmap" in capsys.readouterr().out
    assert_png(tmp_path / "figures" / "semantic_attribution_heatmap.png")


def test_paco_figures_refuses_an_unknown_figure(tmp_path, capsys):
    from experiments.cli import main

    with pytest.raises(SystemExit):
        main(["figures", "--out", str(tmp_path), "--only", "histogram"])
    assert "--only: unknown figures ['histogram']" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------- shield figure


def scanned_shield(steps: int = 320):
    """A real `shield_step` scan (the paper's config, 250 Hz) whose proposals go outside the box, jump in mass
    past what damping backs, raise stiffness (charging the tank) and go missing: (config, traces, proposed)."""
    import jax
    import jax.numpy as jnp

    from paco_jax.config import ShieldConfig
    from paco_jax.shield import shield_init, shield_step
    from paco_jax.types import Proposal, Schedule, ShieldInput

    config = ShieldConfig()
    rng = np.random.default_rng(7)
    k = np.arange(steps)
    segment = k // 20
    mass = np.where(segment % 2 == 0, 0.5, 6.0)[:, None] * np.ones(6)  # a 5.5 kg jump every 20 samples
    damping = np.where(segment % 3 == 0, 900.0, 15.0)[:, None] * np.ones(6)  # above the box, then low
    stiffness = np.where(segment % 4 == 1, 3500.0, 100.0 + 400 * (segment % 4))[:, None] * np.ones(6)
    stiffness[:, 3:] = 5.0
    present = (k % 7) != 3  # some samples carry no proposal: the cache is latched
    present[150:250] = False  # a 0.4 s gap, longer than the 0.3 s freshness limit: recovery
    theta = Schedule(*(jnp.asarray(x, jnp.float32) for x in (mass, damping, stiffness)))
    dt = config.dt_s
    time = (k + 1) * dt
    position = jnp.asarray(rng.uniform(-0.004, 0.004, (steps, 6)), jnp.float32)
    velocity = jnp.asarray(rng.uniform(-0.05, 0.05, (steps, 6)), jnp.float32)
    proposals = Proposal(present=jnp.asarray(present), binding=jnp.zeros(steps, jnp.int32),
                         target_offset=jnp.zeros((steps, 3), jnp.float32), stage=jnp.ones(steps, jnp.int32),
                         recovery_cue=jnp.zeros(steps, bool), theta=theta,
                         issued_s=jnp.asarray(time - 0.01, jnp.float32), received_s=jnp.asarray(time - 0.005, jnp.float32),
                         context_id=jnp.zeros(steps, jnp.int32), binding_valid=jnp.ones(steps, bool),
                         source_id=jnp.ones(steps, jnp.int32))
    inputs = ShieldInput(proposal=proposals, wrench=jnp.zeros((steps, 6), jnp.float32),
                         wrench_stamp_s=jnp.asarray(time, jnp.float32), position=position, velocity=velocity,
                         state_stamp_s=jnp.asarray(time, jnp.float32), time_s=jnp.asarray(time, jnp.float32),
                         dt_s=jnp.full(steps, dt, jnp.float32), context_id=jnp.zeros(steps, jnp.int32),
                         num_bindings=jnp.ones(steps, jnp.int32))
    step = lambda state, sample: shield_step(config, state, sample)  # noqa: E731
    _, traces = jax.jit(lambda i: jax.lax.scan(step, shield_init(config, jnp.float32), i))(inputs)
    add_trial = lambda tree: jax.tree.map(lambda x: np.asarray(x)[None], tree)  # noqa: E731
    return config, add_trial(traces), add_trial(theta)


def test_shield_figure_rebuilds_every_applied_schedule_and_shows_the_three_projections(tmp_path):
    from paco_jax.config import CandidateKind

    config, trace, proposed = scanned_shield()
    kinds = set(np.unique(trace.candidate).tolist())
    assert {CandidateKind.FRESH, CandidateKind.LATCHED, CandidateKind.RECOVERY} <= kinds  # every candidate path
    live = np.ones(trace.beta.shape, bool)
    samples = figures.samples_from_trace(config, trace, proposed, live)
    # The rebuilt candidate, through clip_to_box, project and the recorded beta, is the applied schedule.
    assert samples.rebuild_error < 1e-5
    assert np.any(samples.proposed.damping > 500) and np.all(samples.boxed.damping <= 500)  # (a) clipped
    assert np.any(samples.rho_box < 2 * config.d_margin)  # (b) the mass jumps break the margin in the box...
    assert np.all(samples.rho_pass >= 2 * config.d_margin - 1e-3)  # ...and the projection restores it
    assert np.any(samples.charge > 0)  # (c) stiffness raises charge the tank
    recorded_margin = np.asarray(trace.margin_min)[0]
    assert np.all(recorded_margin >= 2 * config.d_margin - 1e-3)
    drawn = figures.draw_shield_mechanism([("scan", samples)], config, tmp_path / "shield")
    assert_png(drawn.paths[0])
    counts = drawn.values["scan"]
    assert counts["outside_box"] > 0 and counts["margin_short"] > 0 and counts["margin_short_after"] == 0
    assert counts["charged"] > 0


@pytest.mark.slow  # the rebuild the shield figure draws from runs in CI in the shield figure's test
def test_contract_sequences_rebuild_their_proposals():
    """Table 1 (top)'s dynamic sequences, rerun: the proposal rebuilt from each sequence's own stream, through
    the shield's projections and the recorded beta, reproduces every applied schedule; their adversarial
    proposals leave the box and break the margin, and the tank scales some."""
    from paco_jax.config import ShieldConfig

    samples = figures.contract_sequence_samples(2026, sequences=4, steps=500, count=2)
    assert samples.rebuild_error < 1e-5
    assert len(np.unique(samples.trial)) == 2
    counts = figures.shield_counts(samples, ShieldConfig())
    assert counts["outside_box"] > 0 and counts["margin_short"] > 0 and counts["margin_short_after"] == 0


# ------------------------------------------------------------------------------------------- contact traces


class _Trace(NamedTuple):
    stage: np.ndarray


class _Records(NamedTuple):
    wrench: np.ndarray
    done: np.ndarray
    shield: _Trace


def test_contact_traces_align_at_first_contact(tmp_path):
    samples = 400
    wrench = np.zeros((2, samples, 6))
    wrench[0, 100:, 2] = 2.0  # success: contact at sample 100, a steady axial push
    wrench[1, 140:, 2] = 3.0  # failure: contact at sample 140, a lateral spike, ended at sample 250
    wrench[1, 180:200, 0] = 30.0
    done = np.zeros((2, samples), bool)
    done[0, 300:] = True
    done[1, 250:] = True
    stage = np.broadcast_to(np.where(np.arange(samples) < 120, 1, 2), (2, samples))
    records = _Records(wrench, done, _Trace(stage))
    success = figures.contact_trace(records, 0, "oracle", "success", 0.004)
    failure = figures.contact_trace(records, 1, "fixed-admittance", "safety_stop", 0.004)
    assert success.time_s[100] == 0 and failure.time_s[140] == 0  # aligned at first contact
    assert len(success.time_s) == 301 and len(failure.time_s) == 251  # cut where each trial ended
    assert failure.lateral.max() == pytest.approx(30.0)
    drawn = figures.draw_contact_traces(success, failure, tmp_path / "contact", force_limit=6.5)
    assert_png(drawn.paths[0])
    with pytest.raises(ValueError, match="never reaches"):
        figures.contact_trace(_Records(np.zeros((1, 10, 6)), np.zeros((1, 10), bool),
                                       _Trace(np.zeros((1, 10), int))), 0, "x", "timeout", 0.004)


def test_frame_ticks():
    assert figures.frame_ticks(done_sample=999, num_ticks=40, period=25) == (0, 20, 39)
    assert figures.frame_ticks(done_sample=249, num_ticks=40, period=25) == (0, 5, 10)
    assert figures.frame_ticks(done_sample=0, num_ticks=40, period=25) == (0, 0, 1)


# ------------------------------------------------------------------------------------------ visual panel


def test_visual_panel_from_real_frames_of_the_scene(tmp_path):
    """Frames of three Table 1 instances as the rollout camera renders them (`InsertionEnv.render`)."""
    import jax

    from envs.camera import RolloutCamera
    from envs.families import family_config
    from envs.insertion import InsertionEnv
    from experiments.controllers import trial_tasks

    env = InsertionEnv(family_config(camera=RolloutCamera(width=16, height=16)))
    tasks = trial_tasks(2026, 3, env.config.scene)
    render = jax.jit(lambda params, key: env.render(env.reset(params, key)))
    rows = []
    for i in range(3):
        params = jax.tree.map(lambda leaf: jax.numpy.asarray(leaf[i]), tasks)
        views = jax.device_get(render(params, jax.random.key(i)))
        stack = lambda frame: np.stack([np.asarray(frame.rgb)] * 3)  # noqa: E731
        rows.append(figures.VisualRow(f"instance {i}", (0.0, 0.0, 0.0), stack(views.overview), stack(views.wrist)))
    assert rows[0].overview.std() > 0  # the scene is in view, not a blank frame
    drawn = figures.draw_visual_validation(rows, tmp_path / "visual")
    assert_png(drawn.paths[0])


# ------------------------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_paco_figures_end_to_end_on_a_tiny_controllers_sweep(tmp_path, capsys):
    """A real 9-trial controllers sweep, then `paco figures`: the sweep figures are drawn from a rerun of its
    chunk, which reproduces the stored outcomes."""
    from experiments import controllers
    from experiments.cli import main

    settings = controllers.ControllerSettings(trials=3, controllers=("fixed-admittance", "nonsemantic", "oracle"),
                                              chunk=9)
    controllers.run(settings, tmp_path, progress=False)
    write_cells_dir = tmp_path / "table2"
    write_cells_dir.mkdir()
    write_cells(write_cells_dir / "cells.csv")
    assert main(["figures", "--out", str(tmp_path), "--camera-size", "16", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    for name in ("semantic_attribution_heatmap", "shield_mechanism", "visual_validation"):
        assert_png(tmp_path / "figures" / f"{name}.png")
    assert "match the sweep's stored outcomes bit for bit" in out
    contact = tmp_path / "figures" / "contact_traces.png"
    assert contact.exists() or "skipped contact: no instance" in out
