"""The records store (issue 20): a valid last line is kept, an invalid tail is cut and reported,
duplicate keys count once, anything else that breaks the format is one clear error."""

from __future__ import annotations

import json

import pytest

from vertiplan import bench_suite as bs


def _keys(path, **kw):
    return [r["key"] for r in bs.read_records(path, **kw)]


def test_complete_last_record_without_newline_survives_a_resume(tmp_path):
    p = tmp_path / "r.jsonl"
    p.write_bytes(b'{"key": "a"}\n{"key": "b"}')  # e.g. saved by an editor without the final newline
    assert _keys(p) == ["a", "b"]
    bs.append_record(p, {"key": "c"})
    assert _keys(p) == ["a", "b", "c"]
    assert p.read_bytes() == b'{"key": "a"}\n{"key": "b"}\n{"key": "c"}\n'


@pytest.mark.parametrize("tail", [b'{"key": "b", "x"', b"garbage\n", b"\x00\xff\xfe\n\n"])
def test_invalid_last_line_is_reported_then_cut_and_never_poisons_a_resume(tmp_path, tail):
    p = tmp_path / "r.jsonl"
    bs.append_record(p, {"key": "a"})
    with open(p, "ab") as f:
        f.write(tail)
    with pytest.warns(bs.RecordsWarning, match="incomplete last line"):
        assert _keys(p) == ["a"]
    with pytest.warns(bs.RecordsWarning, match="cut an incomplete last line"):
        bs.append_record(p, {"key": "c"})
    bs.append_record(p, {"key": "d"})
    assert _keys(p) == ["a", "c", "d"]  # no warning, no error: the garbage is gone


@pytest.mark.parametrize(
    "text, needle",
    [
        ('{"key": "a"}\nnot json\n{"key": "c"}\n', "corrupt record on line 2"),
        ('{"key": "a"}\n{"key": "b", "x\n{"key": "c"}\n', "corrupt record on line 2"),
        ('[{"key": "a"}, {"key": "b"}]\n', "line 1 is a JSON list"),
        ('{"key": "a"}\n{"task": "t"}\n', "line 2 has no 'key'"),
        ('{"key": "a"}\n{"key": 3}\n', "line 2 has no 'key'"),
    ],
)
def test_format_errors_are_one_clear_error(tmp_path, text, needle):
    p = tmp_path / "r.jsonl"
    p.write_text(text)
    with pytest.raises(ValueError, match=needle):
        bs.read_records(p)


def test_duplicate_keys_count_once_with_a_warning(tmp_path):
    p = tmp_path / "r.jsonl"
    recs = [{"key": "a", "v": 1}, {"key": "b", "v": 2}]
    p.write_text("".join(json.dumps(r) + "\n" for r in recs + [{"key": "a", "v": 3}]))
    with pytest.warns(bs.RecordsWarning, match="1 record"):
        assert bs.read_records(p) == recs  # the first of each key
    # certificates keep every line (the latest per task wins)
    c = tmp_path / "c.jsonl"
    c.write_text('{"task": "t", "certified": false}\n{"task": "t", "certified": true}\n')
    assert bs.load_certificates(c)["t"]["certified"] is True


def test_gzip_records_read_like_plain_ones_and_refuse_appends(tmp_path):
    """Results keep their records gzip-compressed: read with the same format rules; a corrupt one is a
    clear error, and appending (which would break the stream) is refused."""
    import gzip

    plain = tmp_path / "r.jsonl"
    for k in "ab":
        bs.append_record(plain, {"key": k})
    gz = tmp_path / "r.jsonl.gz"
    gz.write_bytes(gzip.compress(plain.read_bytes()))
    assert _keys(gz) == ["a", "b"]
    bad = tmp_path / "bad.jsonl.gz"
    bad.write_bytes(plain.read_bytes())
    with pytest.raises(ValueError, match="not a readable gzip"):
        bs.read_records(bad)
    with pytest.raises(ValueError, match="gzip-compressed"):
        bs.append_record(gz, {"key": "c"})
    assert _keys(gz) == ["a", "b"]
