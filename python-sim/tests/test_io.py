"""anneal_sim.io on files made here: CSV tables, run directories, and the refusals that need no
Rust-written file. That the reader matches the Rust reader on real files is checked from the
Rust side (tests/datasets/interchange.rs, tests/cli/train.rs), which writes them."""

import numpy as np
import pytest

from anneal_sim.io import FormatError, load_dataset, load_run, read_table


def test_read_table_numbers_empty_inf_text_and_bools(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("update,phase,tau,var_ratio,selected\n50,behavior-cloning,inf,,false\n100,regularised,2.5,1.25,true\n")
    t = read_table(p)
    assert t["update"].tolist() == [50.0, 100.0]
    assert t["phase"].tolist() == ["behavior-cloning", "regularised"]
    assert np.isinf(t["tau"][0]) and t["tau"][1] == 2.5
    assert np.isnan(t["var_ratio"][0]) and t["var_ratio"][1] == 1.25
    assert t["selected"].dtype == bool and t["selected"].tolist() == [False, True]


def test_read_table_refuses_a_ragged_row(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("a,b\n1,2\n3\n")
    with pytest.raises(FormatError, match="line 3 has 1 fields, the header has 2"):
        read_table(p)


def test_load_run_names_the_missing_file(tmp_path):
    (tmp_path / "config.toml").write_text('algo = "bc"\n')
    (tmp_path / "run.json").write_text('{"algo": "bc"}')
    with pytest.raises(FormatError, match="metrics.csv is missing"):
        load_run(tmp_path)
    (tmp_path / "metrics.csv").write_text("update,kl\n50,0.1\n")
    (tmp_path / "checkpoints" / "u0000000050").mkdir(parents=True)
    r = load_run(tmp_path)
    assert r.config == {"algo": "bc"} and r.checkpoints == [50]
    assert r.selection is None and r.evaluation is None and r.eval_during is None
    assert r.metrics["kl"].tolist() == [0.1]


def test_load_dataset_refuses_missing_empty_and_foreign_files(tmp_path):
    with pytest.raises(FormatError, match="No such file"):
        load_dataset(tmp_path / "nope.anneal")
    empty = tmp_path / "empty.anneal"
    empty.write_bytes(b"")
    with pytest.raises(FormatError, match="not an anneal dataset"):
        load_dataset(empty)
    other = tmp_path / "x.npy"
    np.save(other, np.zeros(3))
    with pytest.raises(FormatError, match="bad magic"):
        load_dataset(other)
