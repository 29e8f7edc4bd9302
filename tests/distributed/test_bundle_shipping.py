"""Shipping an encoder bundle to actors: the files travel as bytes, and the directory an actor
writes them into is gone once the bundle is loaded (one leaked directory per actor per run
filled /tmp before)."""

from __future__ import annotations

from pathlib import Path

from hanoiworld_jax.distributed.collectors import bundle_files, written_bundle


def test_written_bundle__same_files_and_removed_on_exit(tmp_path):
    source = tmp_path / "bundle"
    (source / "backbone").mkdir(parents=True)
    (source / "bundle.json").write_bytes(b'{"a": 1}')
    (source / "backbone" / "params.msgpack").write_bytes(bytes(range(256)))
    files = bundle_files(source)
    with written_bundle(files) as path:
        assert path is not None and Path(path) != source
        assert bundle_files(path) == files
    assert not Path(path).exists()


def test_written_bundle__no_files_is_no_bundle():
    with written_bundle(None) as path:
        assert path is None
