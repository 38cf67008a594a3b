"""``dexjax.autotune``: the shipped XLA autotune tables and their copy into the compile cache."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import jax
import pytest

from dexjax import autotune

CARD = "699b92c0fb30cb16"


def _table(path: Path, entries: dict[str, bytes]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with tarfile.open(path, "w:gz") as tar:
        for name, data in entries.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return path


def test_seed_copies_missing_entries_and_keeps_the_caches_own(tmp_path):
    """Every entry the folder lacks is copied byte for byte; an entry already there (the
    cache's own result) is left as it is; a second seeding copies nothing."""
    tables = tmp_path / "tables"
    _table(tables / "a.tgz", {f"{CARD}/{'1' * 32}.pb": b"one", f"{CARD}/{'2' * 32}.pb": b"two"})
    _table(tables / "b.tgz", {f"{'f' * 16}/{'3' * 32}.pb": b"other card"})
    folder = tmp_path / "cache" / autotune.CACHE_SUBDIR
    (folder / CARD).mkdir(parents=True)
    (folder / CARD / f"{'2' * 32}.pb").write_bytes(b"the cache's own")
    assert autotune.seed_cache(tables, folder) == 2
    assert (folder / CARD / f"{'1' * 32}.pb").read_bytes() == b"one"
    assert (folder / CARD / f"{'2' * 32}.pb").read_bytes() == b"the cache's own"
    assert (folder / ("f" * 16) / f"{'3' * 32}.pb").read_bytes() == b"other card"
    assert autotune.seed_cache(tables, folder) == 0
    assert not list(folder.rglob("*.tmp")), list(folder.rglob("*"))


@pytest.mark.parametrize("name", ["../evil.pb", f"/{CARD}/{'1' * 32}.pb", f"{CARD}/notes.txt",
                                  f"{CARD}/sub/{'1' * 32}.pb"])
def test_seed_rejects_a_member_that_is_not_an_entry_before_writing(tmp_path, name):
    """A member outside ``<hex>/<hex>.pb`` (a path out of the folder, an absolute path, another
    file) stops the copy with an error naming it, and nothing of that archive is written."""
    tables = _table(tmp_path / "t" / "bad.tgz",
                    {f"{CARD}/{'1' * 32}.pb": b"fine", name: b"x"}).parent
    folder = tmp_path / "cache"
    with pytest.raises(ValueError, match="is not a <card>/<key>.pb file"):
        autotune.seed_cache(tables, folder)
    assert not folder.exists() or not any(folder.rglob("*")), list(folder.rglob("*"))


def test_no_folder_no_table_no_gpu_copies_nothing(tmp_path, monkeypatch):
    """No persistent cache, an empty table folder, ``train.autotune_table=False`` or the CPU
    backend: nothing is copied and no folder is made."""
    old = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        assert autotune.cache_folder() is None
        assert autotune.seed_cache() == 0
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
    assert autotune.seed_cache(tmp_path / "none", tmp_path / "f") == 0
    assert not (tmp_path / "f").exists()
    calls = []
    monkeypatch.setattr(autotune, "seed_cache", lambda: calls.append(1) or 7)
    assert autotune.seed_for_run(True, "cpu") == 0
    assert autotune.seed_for_run(False, "gpu") == 0
    assert autotune.seed_for_run(True, "gpu") == 7 and calls == [1]


def test_cache_folder_follows_jax_settings(tmp_path):
    """The folder is where jax points XLA: ``<cache>/xla_gpu_per_fusion_autotune_cache_dir``,
    and None when ``jax_persistent_cache_enable_xla_caches`` leaves that cache out."""
    old = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_enable_xla_caches)
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path))
        jax.config.update("jax_persistent_cache_enable_xla_caches",
                          "xla_gpu_per_fusion_autotune_cache_dir")
        assert autotune.cache_folder() == tmp_path / autotune.CACHE_SUBDIR
        jax.config.update("jax_persistent_cache_enable_xla_caches", "all")
        assert autotune.cache_folder() == tmp_path / autotune.CACHE_SUBDIR
        jax.config.update("jax_persistent_cache_enable_xla_caches", "xla_gpu_kernel_cache_file")
        assert autotune.cache_folder() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", old[0])
        jax.config.update("jax_persistent_cache_enable_xla_caches", old[1])


def test_record_then_seed_round_trips(tmp_path):
    """``record`` packs a cache's results (and only ``<card>/<key>.pb`` files) into a table
    that ``seed_cache`` restores byte for byte; an empty cache is an error that says so."""
    src = tmp_path / "cache" / autotune.CACHE_SUBDIR / CARD
    src.mkdir(parents=True)
    for i in range(3):
        (src / f"{i:032x}.pb").write_bytes(bytes([i]) * (10 + i))
    (src / "stray.txt").write_text("not an entry")
    (src / "not-a-key.pb").write_text("not an entry either")
    out = tmp_path / "tables" / "t.tgz"
    assert autotune.record(tmp_path / "cache", out) == 3
    folder = tmp_path / "seeded"
    assert autotune.seed_cache(out.parent, folder) == 3
    for i in range(3):
        assert (folder / CARD / f"{i:032x}.pb").read_bytes() == bytes([i]) * (10 + i)
    assert sorted(p.name for p in (folder / CARD).iterdir()) == [f"{i:032x}.pb" for i in range(3)]
    with pytest.raises(FileNotFoundError, match="no autotune results"):
        autotune.record(tmp_path / "empty", tmp_path / "x.tgz")


def test_record_skip_tables_keeps_the_cards_own_and_the_old_table(tmp_path, monkeypatch,
                                                                 capsys):
    """Growing a table after a run with the tables on: ``skip_tables`` leaves out what another
    table holds (another card's entries the run copied in), keeps ``out``'s old entries and the
    run's new ones; nothing left is an error; the CLI's ``--skip-shipped`` reads TABLE_DIR."""
    tables = tmp_path / "tables"
    other, mine = "e" * 16, CARD
    _table(tables / "other.tgz", {f"{other}/{'1' * 32}.pb": b"other card"})
    _table(tables / "mine.tgz", {f"{mine}/{'2' * 32}.pb": b"old"})
    cache = tmp_path / "cache"
    folder = cache / autotune.CACHE_SUBDIR
    assert autotune.seed_cache(tables, folder) == 2
    (folder / mine / f"{'3' * 32}.pb").write_bytes(b"new")
    assert autotune.record(cache, tables / "mine.tgz", skip_tables=tables) == 2
    with tarfile.open(tables / "mine.tgz") as tar:
        assert sorted(m.name for m in tar.getmembers()) == [f"{mine}/{'2' * 32}.pb",
                                                             f"{mine}/{'3' * 32}.pb"]
    assert autotune.record(cache, tmp_path / "all.tgz") == 3  # without: every entry
    only_other = tmp_path / "c2"
    autotune.seed_cache(tables, only_other / autotune.CACHE_SUBDIR)
    (only_other / autotune.CACHE_SUBDIR / mine / f"{'2' * 32}.pb").unlink()
    (only_other / autotune.CACHE_SUBDIR / mine / f"{'3' * 32}.pb").unlink()
    with pytest.raises(FileNotFoundError, match="that no other table"):
        autotune.record(only_other, tmp_path / "x.tgz", skip_tables=tables)
    monkeypatch.setattr(autotune, "TABLE_DIR", tables)
    autotune.main(["record", "--cache", str(cache), "--out", str(tables / "mine.tgz"),
                   "--skip-shipped"])
    assert "mine.tgz: 2 autotune results" in capsys.readouterr().out  # 3 without the flag


def test_check_splits_a_runs_results_into_the_tables_and_its_own(tmp_path, capsys):
    """``check`` counts, per card folder, the entries a table supplied and the ones the run
    autotuned itself (names only: contents may differ); stray files are not entries. The CLI
    prints one line a card and the ``record`` command when a run made results of its own."""
    tables = tmp_path / "tables"
    _table(tables / "a.tgz", {f"{CARD}/{'1' * 32}.pb": b"one", f"{CARD}/{'2' * 32}.pb": b"two"})
    cache = tmp_path / "cache"
    folder = cache / autotune.CACHE_SUBDIR
    assert autotune.check(cache, tables) == {}
    assert autotune.seed_cache(tables, folder) == 2
    assert autotune.check(cache, tables) == {CARD: {"entries": 2, "from_tables": 2, "own": 0}}
    (folder / CARD / f"{'3' * 32}.pb").write_bytes(b"autotuned by the run")
    (folder / CARD / f"{'2' * 32}.pb").write_bytes(b"re-tuned: the name is still the table's")
    (folder / ("e" * 16)).mkdir()
    (folder / ("e" * 16) / f"{'4' * 32}.pb").write_bytes(b"another card")
    (folder / CARD / "stray.txt").write_text("not an entry")
    assert autotune.check(cache, tables) == {
        CARD: {"entries": 3, "from_tables": 2, "own": 1},
        "e" * 16: {"entries": 1, "from_tables": 0, "own": 1}}
    autotune.main(["check", "--cache", str(cache)])  # the shipped tables: none of these names
    out = capsys.readouterr().out
    assert f"{CARD}: 3 results, 0 in dexjax's tables, 3 in none" in out, out
    assert "python -m dexjax.autotune record" in out, out
    autotune.main(["check", "--cache", str(tmp_path / "empty")])
    assert "no autotune results" in capsys.readouterr().out


def test_check_counts_the_whole_shipped_table_as_supplied(tmp_path):
    """Oracle on the real table: a cache seeded from ``dexjax/autotune_tables`` alone (as a
    run whose every program the table covers leaves it) has every entry from the tables."""
    n = autotune.seed_cache(autotune.TABLE_DIR, tmp_path / "c" / autotune.CACHE_SUBDIR)
    report = autotune.check(tmp_path / "c")
    assert n > 0 and sum(r["entries"] for r in report.values()) == n, (n, report)
    assert all(r["own"] == 0 and r["from_tables"] == r["entries"] for r in report.values())


def test_the_shipped_table_is_valid_and_documented():
    """The package's tables: one card folder each, only entries, the count the README's row
    states (the H100 table: session 53's 839 reach and session 56's 610 pointer results; the
    H200 table of session 55: 824 reach and 606 pointer results)."""
    want = {"NVIDIA_H100_80GB_HBM3-jaxlib0.11.2.tgz": (CARD, 1449),
            "NVIDIA_H200-jaxlib0.11.2.tgz": ("ed0e56ab8b2a0ecb", 1430)}
    tables = sorted(autotune.TABLE_DIR.glob("*.tgz"))
    assert [t.name for t in tables] == sorted(want), tables
    readme = (autotune.TABLE_DIR / "README.md").read_text()
    for t in tables:
        card, n = want[t.name]
        with tarfile.open(t) as tar:
            names = [m.name for m in tar.getmembers() if m.isfile()]
        assert len(names) == n and {x.split("/")[0] for x in names} == {card}, names[:3]
        row = next(line for line in readme.splitlines() if line.startswith(f"| `{t.name}`"))
        assert card in row and f"| {n} |" in row, row


def test_an_unwritable_cache_is_a_warning_not_an_error(tmp_path, monkeypatch):
    """The table only saves compile time: a cache folder that cannot be written warns and the
    run goes on (``seed_for_run`` returns 0)."""
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder should be")
    monkeypatch.setattr(autotune, "cache_folder", lambda: blocker / autotune.CACHE_SUBDIR)
    with pytest.warns(UserWarning, match="autotune table was not copied"):
        assert autotune.seed_for_run(True, "gpu") == 0
    assert blocker.read_text().startswith("a file")


def test_a_disabled_compile_cache_has_no_autotune_folder(tmp_path):
    """``jax_enable_compilation_cache=False``: jax gives XLA no autotune folder, so none is
    seeded even with a cache folder set."""
    old = (jax.config.jax_compilation_cache_dir, jax.config.jax_enable_compilation_cache)
    try:
        jax.config.update("jax_compilation_cache_dir", str(tmp_path))
        jax.config.update("jax_enable_compilation_cache", False)
        assert autotune.cache_folder() is None
    finally:
        jax.config.update("jax_compilation_cache_dir", old[0])
        jax.config.update("jax_enable_compilation_cache", old[1])
