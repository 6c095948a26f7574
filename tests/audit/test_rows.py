import json

import pytest

from crest_train.audit.rows import RowWriter, read_rows, row_key


def _row(i, **kw):
    base = dict(
        stage="0_base",
        kind="crest",
        split="audit",
        state_id=f"s{i}",
        family="robot_joint",
        sigma=0.01,
        seed_index=0,
        policy_id="p",
        success=True,
        status="ok",
    )
    return {**base, **kw}


def test_append_skips_existing_keys_and_survives_reopen(tmp_path):
    path = tmp_path / "rows.jsonl"
    w = RowWriter(path)
    assert w.append([_row(0), _row(1)]) == 2
    assert w.append([_row(1), _row(2)]) == 1
    w2 = RowWriter(path)  # a resumed run
    assert w2.has(row_key(_row(2)))
    assert w2.append([_row(0, success=False)]) == 0  # never overwritten
    rows = read_rows(path)
    assert [r["state_id"] for r in rows] == ["s0", "s1", "s2"]
    assert rows[0]["success"] is True


def test_torn_last_line_is_ignored_and_repaired(tmp_path):
    path = tmp_path / "rows.jsonl"
    path.write_text(json.dumps(_row(0)) + "\n" + '{"stage": "0_ba')
    assert len(read_rows(path)) == 1
    w = RowWriter(path)
    w.append([_row(5)])
    rows = read_rows(path)
    assert [r["state_id"] for r in rows] == ["s0", "s5"]
    assert (tmp_path / "rows.jsonl.torn").read_text().startswith('{"stage": "0_ba')


def test_corrupt_middle_line_names_file_and_line(tmp_path):
    path = tmp_path / "rows.jsonl"
    path.write_text(json.dumps(_row(0)) + "\nnot json\n" + json.dumps(_row(1)) + "\n")
    with pytest.raises(ValueError, match=r"rows.jsonl:2: not a JSON row"):
        read_rows(path)
