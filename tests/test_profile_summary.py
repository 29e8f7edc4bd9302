"""benchmarks.profile_summary on a hand-made trace and HLO text."""

from __future__ import annotations

import gzip
import json

import pytest

from benchmarks import profile_summary

HLO = """
%fused_computation.7 (param_0: f32[4,8]) -> f32[4,8] {
  %dot.1 = f32[4,8]{1,0} dot(%param_0, %param_0), metadata={op_name="jit(step)/jvp(TwoHotHead)/mlp/dense/dot_general"}
  ROOT %reduce.2 = f32[4]{0} reduce(%dot.1), metadata={op_name="jit(step)/reduce_sum"}
}

ENTRY %main {
  %ynn_fusion.7 = f32[4,8]{1,0} fusion(%p), kind=kCustom, calls=%fused_computation.7, metadata={op_name="jit(step)/reduce_sum"}
  %add.3 = f32[4]{0} add(%a, %b), metadata={op_name="jit(step)/while/body/closed_call/RSSMNet.gru_step/add"}
  %copy.4 = f32[4]{0} copy(%a), metadata={op_name="jit(step)/transpose(jvp(Actor))/mlp/copy"}
}
"""  # noqa: E501


def write_trace(path, events):
    meta = [{"ph": "M", "pid": 1, "tid": 2, "name": "thread_name", "args": {"name": "XLAEigen"}}]
    with gzip.open(path, "wt") as fh:
        json.dump({"traceEvents": meta + events}, fh)


def test_summary__groups_ops_by_module_pass_and_scan(tmp_path):
    events = [
        {"ph": "X", "pid": 1, "tid": 2, "name": name, "dur": dur, "ts": 0}
        for name, dur in (
            ("ynn_fusion.7", 3000.0),
            ("add.3", 1000.0),
            ("copy.4", 2000.0),
            ("ThunkExecutor::Execute", 9000.0),  # an envelope, not an op
        )
    ]
    trace = tmp_path / "run" / "vm.trace.json.gz"
    trace.parent.mkdir()
    write_trace(trace, events)
    (tmp_path / "run" / "hlo.txt").write_text(HLO)
    parts = profile_summary.hlo_parts(HLO)
    # The fusion is named by the matmul inside it, not by its reduce root.
    assert parts["ynn_fusion.7"] == "TwoHotHead: forward (grad)"
    assert parts["add.3"] == "RSSMNet: no grad [scan]"
    assert parts["copy.4"] == "Actor: backward"
    by_part, _, total = profile_summary.summarize(trace, steps=2, parts=parts)
    assert total == pytest.approx(3.0)  # (3 + 1 + 2) ms over 2 steps; the envelope is dropped
    assert by_part["TwoHotHead: forward (grad)"][0] == pytest.approx(1.5)
    assert profile_summary.main([str(tmp_path), "--steps", "2"]) == 0


def test_newest_trace__explains_a_missing_trace(tmp_path):
    with pytest.raises(FileNotFoundError, match="--profile"):
        profile_summary.newest_trace(tmp_path)
