"""The resumable sweep engine (experiments/sweep.py) on a cheap chunk function: chunking and padding, resume
that skips finished chunks, the manifest check, corrupt and foreign chunk files, --fresh, the lock."""

import json

import numpy as np
import pytest

from experiments import sweep as sweeps

MANIFEST = {"table": "fake", "seed": 7, "controllers": ["a", "b"], "trials": 10}


class Recorder:
    """A chunk function (item i -> i^2 and a bool) that records every call's padded item indices."""

    def __init__(self, fail_on_call=None):
        self.calls, self.fail_on_call = [], fail_on_call

    def __call__(self, items):
        self.calls.append(items.copy())
        if self.fail_on_call is not None and len(self.calls) == self.fail_on_call:
            raise KeyboardInterrupt  # stands in for a kill between two chunks
        return {"square": (items ** 2).astype(np.float32), "odd": items % 2 == 1, "pair": np.stack([items, -items], 1)}


def expected(items):
    items = np.arange(items)
    return {"square": (items ** 2).astype(np.float32), "odd": items % 2 == 1, "pair": np.stack([items, -items], 1)}


def run(tmp_path, function, *, items=10, chunk=4, manifest=MANIFEST, fresh=False):
    with sweeps.open_sweep(tmp_path, "fake", manifest, items=items, chunk_size=chunk, fresh=fresh) as sweep:
        return sweep.run(function, progress=False, note="rev-1")


def assert_same(result, reference):
    assert set(result.outcomes) == set(reference)
    for key, value in reference.items():
        np.testing.assert_array_equal(result.outcomes[key], value)
        assert result.outcomes[key].dtype == value.dtype


def test_items_are_chunked_and_the_last_chunk_is_padded_by_repeating_its_last_item(tmp_path):
    recorder = Recorder()
    result = run(tmp_path, recorder)
    assert [list(call) for call in recorder.calls] == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 9, 9]]
    assert_same(result, expected(10))  # the padded rows are dropped
    assert (result.loaded_chunks, result.computed_chunks, result.notes) == (0, 3, ("rev-1",) * 3)
    assert sorted(p.name for p in (tmp_path / "fake").glob("chunk-*.npz")) == [
        "chunk-00000.npz", "chunk-00001.npz", "chunk-00002.npz"]
    stored = json.loads((tmp_path / "fake" / "manifest.json").read_text())
    assert stored == dict(MANIFEST, sweep_items=10, sweep_chunk_size=4)


def test_a_resumed_sweep_loads_finished_chunks_and_computes_only_the_rest(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, Recorder(fail_on_call=3))  # chunks 0 and 1 were saved, the kill came in chunk 2
    resumed = Recorder()
    result = run(tmp_path, resumed)
    assert [list(call) for call in resumed.calls] == [[8, 9, 9, 9]]
    assert (result.loaded_chunks, result.computed_chunks) == (2, 1)
    assert_same(result, expected(10))
    again = Recorder()
    assert_same(run(tmp_path, again), expected(10))
    assert again.calls == []


def test_a_different_manifest_fails_before_any_work_naming_every_differing_field(tmp_path):
    run(tmp_path, Recorder())
    recorder = Recorder()
    with pytest.raises(sweeps.SweepMismatch) as error:
        run(tmp_path, recorder, manifest=dict(MANIFEST, seed=8, trials=12))
    message = str(error.value)
    assert "seed (this run 8, stored 7)" in message and "trials (this run 12, stored 10)" in message
    assert "controllers" not in message and "--fresh" in message and "--out" in message
    assert recorder.calls == []
    with pytest.raises(sweeps.SweepMismatch, match=r"sweep_chunk_size \(this run 5, stored 4\)"):
        run(tmp_path, recorder, chunk=5)
    with pytest.raises(sweeps.SweepMismatch, match=r"extra \(this run 1, stored \"<absent>\"\)"):
        run(tmp_path, recorder, manifest=dict(MANIFEST, extra=1))
    assert recorder.calls == []


def test_fresh_deletes_the_old_chunks_and_starts_over_with_the_new_manifest(tmp_path):
    run(tmp_path, Recorder())
    (tmp_path / "fake" / "notes.txt").write_text("not ours")
    recorder = Recorder()
    result = run(tmp_path, recorder, manifest=dict(MANIFEST, seed=8), items=6, chunk=3, fresh=True)
    assert [list(call) for call in recorder.calls] == [[0, 1, 2], [3, 4, 5]]
    assert_same(result, expected(6))
    assert sorted(p.name for p in (tmp_path / "fake").glob("chunk-*")) == ["chunk-00000.npz", "chunk-00001.npz"]
    assert (tmp_path / "fake" / "notes.txt").exists()  # only the sweep's own files are deleted


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty", "foreign manifest", "other items"])
def test_a_corrupt_or_foreign_chunk_file_is_ignored_and_recomputed(tmp_path, damage):
    run(tmp_path, Recorder())
    path = tmp_path / "fake" / "chunk-00001.npz"
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    elif damage == "garbage":
        path.write_bytes(b"\x00not a zip" * 10)
    elif damage == "empty":
        path.write_bytes(b"")
    else:  # a whole file, but written for another manifest or for other items
        other = (tmp_path / "other")
        other.mkdir()
        manifest = dict(MANIFEST, seed=99) if damage == "foreign manifest" else MANIFEST
        with sweeps.open_sweep(other, "fake", manifest, items=12, chunk_size=4) as sweep:
            sweep.run(Recorder(), progress=False)
        source = other / "fake" / ("chunk-00001.npz" if damage == "foreign manifest" else "chunk-00002.npz")
        path.write_bytes(source.read_bytes())
    recorder = Recorder()
    result = run(tmp_path, recorder)
    assert [list(call) for call in recorder.calls] == [[4, 5, 6, 7]]
    assert_same(result, expected(10))


def test_a_temporary_file_left_by_a_killed_write_is_ignored_and_cleaned_up(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, Recorder(fail_on_call=2))
    folder = tmp_path / "fake"
    leftover = folder / (sweeps.TEMP_PREFIX + "chunk-00001.npz.abc123")
    leftover.write_bytes(b"half a zip")
    recorder = Recorder()
    result = run(tmp_path, recorder)
    assert [list(call) for call in recorder.calls] == [[4, 5, 6, 7], [8, 9, 9, 9]]
    assert_same(result, expected(10))
    assert not leftover.exists()


def test_a_sweep_held_by_another_opener_is_refused(tmp_path):
    with (sweeps.open_sweep(tmp_path, "fake", MANIFEST, items=10, chunk_size=4),
          pytest.raises(sweeps.SweepBusy, match="another process is running the sweep")):
        sweeps.open_sweep(tmp_path, "fake", MANIFEST, items=10, chunk_size=4)


def test_finished_item_reads_one_items_row_from_a_finished_chunk_and_none_from_a_missing_one(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, Recorder(fail_on_call=2))
    folder = tmp_path / "fake"
    row = sweeps.finished_item(folder, 2)
    assert row["square"] == 4 and not row["odd"] and list(row["pair"]) == [2, -2]
    assert sweeps.finished_item(folder, 5) is None
    with pytest.raises(ValueError, match=r"item index must be in \[0, 10\)"):
        sweeps.finished_item(folder, 10)
    with pytest.raises(FileNotFoundError, match="no sweep in"):
        sweeps.finished_item(tmp_path / "nowhere", 0)


@pytest.mark.parametrize("kwargs, message", [
    ({"items": 0}, "sweep items must be an integer >= 1"),
    ({"chunk_size": 0}, "sweep chunk_size must be an integer >= 1"),
    ({"name": "../up"}, "sweep name must be"),
    ({"manifest": {"sweep_items": 3}}, "the sweep engine's own"),
    ({"manifest": {"bad": object()}}, "JSON-serialisable"),
])
def test_bad_sweep_arguments_are_refused_naming_the_argument(tmp_path, kwargs, message):
    arguments = {"name": "fake", "manifest": MANIFEST, "items": 10, "chunk_size": 4} | kwargs
    with pytest.raises(ValueError, match=message):
        sweeps.open_sweep(tmp_path, arguments.pop("name"), arguments.pop("manifest"), **arguments)


def test_a_chunk_function_returning_the_wrong_number_of_rows_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="'square' must have 4 rows"):
        run(tmp_path, lambda items: {"square": items[:2]})


def _code_tree(root, text):
    (root / "paco_jax").mkdir(parents=True, exist_ok=True)
    (root / "paco_jax" / "shield.py").write_text(text)
    (root / "paco_jax" / "config.py").write_text("A = 1\n")
    return sweeps.code_digest(packages=("paco_jax",), root=root)


def test_resuming_after_the_code_changed_is_refused_naming_the_changed_file(tmp_path):
    source = tmp_path / "src"
    old, new = _code_tree(source, "x = 1\n"), _code_tree(source, "x = 2\n")
    assert old != new and set(old) == {"paco_jax/config.py", "paco_jax/shield.py"}
    with pytest.raises(KeyboardInterrupt):
        with sweeps.open_sweep(tmp_path, "fake", MANIFEST, items=10, chunk_size=4, code=old) as sweep:
            sweep.run(Recorder(fail_on_call=2), progress=False)
    with pytest.raises(sweeps.SweepCodeChanged, match=r"computed by other code: paco_jax/shield.py \(changed\)"):
        sweeps.open_sweep(tmp_path, "fake", MANIFEST, items=10, chunk_size=4, code=new)
    # The same code resumes; an explicit override resumes too and says which files changed.
    with sweeps.open_sweep(tmp_path, "fake", MANIFEST, items=10, chunk_size=4, code=old) as sweep:
        assert sweep.code_changes == ()
    resumed = Recorder()
    with sweeps.open_sweep(tmp_path, "fake", MANIFEST, items=10, chunk_size=4, code=new,
                           allow_code_change=True) as sweep:
        assert sweep.code_changes == ("paco_jax/shield.py (changed)",)
        result = sweep.run(resumed, progress=False)
    assert len(resumed.calls) == 2 and result.loaded_chunks == 1  # the finished chunk was kept
    assert_same(result, expected(10))


def test_a_new_or_removed_source_file_counts_as_a_code_change(tmp_path):
    old = {"paco_jax/a.py": "1", "paco_jax/b.py": "2"}
    new = {"paco_jax/a.py": "1", "paco_jax/c.py": "3"}
    assert sweeps.code_differences(new, old) == ["paco_jax/c.py (new)", "paco_jax/b.py (removed)"]
