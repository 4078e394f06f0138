"""Resumable pipeline stages: skipped on unchanged inputs, re-run on changes, resumed after a crash."""

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from teamdfa.verify.pipeline import Pipeline, content_hash, tree_digest


def _stage(calls, value):
    def run(folder):
        calls.append(value)
        (folder / "out.txt").write_text(str(value))
        return {"value": value}

    return run


def test_unchanged_inputs_skip_and_changed_inputs_rerun(tmp_path):
    calls = []
    assert Pipeline(tmp_path, echo=False).run("a", {"x": 1}, _stage(calls, 1)) == {"value": 1}
    again = Pipeline(tmp_path, echo=False)
    assert again.run("a", {"x": 1}, _stage(calls, 1)) == {"value": 1}
    assert again.records["a"].skipped
    Pipeline(tmp_path, echo=False).run("a", {"x": 2}, _stage(calls, 2))
    assert calls == [1, 2]


def test_a_deleted_output_reruns_the_stage(tmp_path):
    calls = []
    Pipeline(tmp_path, echo=False).run("a", {}, _stage(calls, 1))
    (tmp_path / "a" / "out.txt").unlink()
    Pipeline(tmp_path, echo=False).run("a", {}, _stage(calls, 1))
    assert calls == [1, 1]


def test_interrupted_run_resumes_after_the_last_finished_stage(tmp_path):
    calls = []

    def crash(folder):
        raise KeyboardInterrupt

    pipe = Pipeline(tmp_path, echo=False)
    pipe.run("first", {}, _stage(calls, "first"))
    with pytest.raises(KeyboardInterrupt):
        pipe.run("second", {}, crash)
    resumed = Pipeline(tmp_path, echo=False)
    resumed.run("first", {}, _stage(calls, "first"))
    resumed.run("second", {}, _stage(calls, "second"))
    assert calls == ["first", "second"]
    manifest = json.loads((tmp_path / "pipeline.json").read_text())
    assert set(manifest["stages"]) == {"first", "second"}


def test_damaged_manifest_costs_only_a_rerun(tmp_path):
    calls = []
    Pipeline(tmp_path, echo=False).run("a", {}, _stage(calls, 1))
    (tmp_path / "pipeline.json").write_text("{not json")
    Pipeline(tmp_path, echo=False).run("a", {}, _stage(calls, 1))
    assert calls == [1, 1]


@settings(max_examples=50, deadline=None)
@given(st.dictionaries(st.text(max_size=5), st.integers() | st.text(max_size=5), max_size=5))
def test_content_hash_ignores_key_order(mapping):
    reordered = dict(reversed(list(mapping.items())))
    assert content_hash(mapping) == content_hash(reordered)


def test_tree_digest_sees_content_not_times(tmp_path):
    (tmp_path / "f").write_text("a")
    first = tree_digest(tmp_path)
    (tmp_path / "f").write_text("a")
    assert tree_digest(tmp_path) == first
    (tmp_path / "f").write_text("b")
    assert tree_digest(tmp_path) != first
