"""The wheel-service reader: good files load in SI units, bad ones name file, line and column."""

from __future__ import annotations

import gzip

import numpy as np
import pytest

from services.estimator.dataset.reader import (
    DEFAULT_MAPPING,
    DatasetFormatError,
    load_dataset,
    load_mapping,
    load_mapping_and_profile,
    read_wheel_csv,
)

from wheel_csv import HEADER, PERIOD_S, wheel_rows, write_csv


def test_good_file_loads_in_si_units(tmp_path):
    mapping = load_mapping()
    run = read_wheel_csv(write_csv(tmp_path / "pro_00.csv", HEADER, wheel_rows(20)), mapping, terrain="ICE")
    assert run.n_samples == 20
    assert run.current_a.shape == (20, 2) and run.speed_mps.shape == (20, 2)
    assert run.current_a[3, 0] == pytest.approx(1.53)
    assert run.speed_mps[0].tolist() == [0.3, 0.31]
    assert run.terrain == "ICE" and run.row_labels is None


def test_missing_column_names_the_column_and_line_1(tmp_path):
    path = write_csv(tmp_path / "pro_00.csv", "time,curL,velL,velR", [r.rsplit(",", 4)[0] for r in wheel_rows(5)])
    with pytest.raises(DatasetFormatError) as err:
        read_wheel_csv(path, load_mapping())
    message = str(err.value)
    assert str(path) in message and "line 1" in message and "'curR'" in message


def test_bad_number_names_line_and_column(tmp_path):
    rows = wheel_rows(10)
    rows[6] = rows[6].replace(",2.0,", ",two,")
    path = write_csv(tmp_path / "pro_00.csv", HEADER, rows)
    with pytest.raises(DatasetFormatError, match=r"line 8, column 3 \('curR'\): 'two' is not a number"):
        read_wheel_csv(path, load_mapping())


def test_non_finite_and_short_rows_are_errors(tmp_path):
    rows = wheel_rows(10)
    rows[2] = rows[2].replace(",0.3,", ",nan,")
    with pytest.raises(DatasetFormatError, match=r"line 4, column 4 \('velL'\).*finite"):
        read_wheel_csv(write_csv(tmp_path / "a.csv", HEADER, rows), load_mapping())
    rows = wheel_rows(10)
    rows[4] = "0.6,1.0,1.0"
    with pytest.raises(DatasetFormatError, match=r"line 6: 3 fields, the header has 5"):
        read_wheel_csv(write_csv(tmp_path / "b.csv", HEADER, rows), load_mapping())


def test_non_uniform_time_names_the_row(tmp_path):
    rows = wheel_rows(12)
    rows = rows[:7] + rows[8:]  # a dropped sample: one step of two periods
    with pytest.raises(DatasetFormatError, match=r"line 9, column 1 \('time'\): time step 0.307692 s"):
        read_wheel_csv(write_csv(tmp_path / "pro_00.csv", HEADER, rows), load_mapping())


def test_negative_unsigned_current_is_an_error(tmp_path):
    rows = wheel_rows(6)
    rows[1] = rows[1].replace(",2.0,", ",-2.0,")
    with pytest.raises(DatasetFormatError, match=r"line 3, column 3 \('curR'\): negative current"):
        read_wheel_csv(write_csv(tmp_path / "pro_00.csv", HEADER, rows), load_mapping())


def test_empty_and_header_only_files(tmp_path):
    (tmp_path / "e.csv").write_text("")
    with pytest.raises(DatasetFormatError, match="line 1: empty file"):
        read_wheel_csv(tmp_path / "e.csv", load_mapping())
    with pytest.raises(DatasetFormatError, match="fewer than two data rows"):
        read_wheel_csv(write_csv(tmp_path / "h.csv", HEADER, []), load_mapping())


def test_another_dataset_loads_through_its_own_mapping(tmp_path):
    """Other column names, milliseconds, milliamperes and rad/s wheel speeds."""
    shipped = DEFAULT_MAPPING.read_text()
    custom = (
        shipped.replace('time = "time"', 'time = "stamp_ms"')
        .replace('current_left = "curL"', 'current_left = "i_l"')
        .replace('time = "s" ', 'time = "ms"')
        .replace('current = "A" ', 'current = "mA"')
        .replace('speed = "m/s"', 'speed = "rad/s"')
    )
    mapping_path = tmp_path / "other.toml"
    mapping_path.write_text(custom)
    mapping, profile = load_mapping_and_profile(mapping_path)
    assert mapping.units.time == "ms" and mapping.units.current == "mA" and mapping.units.speed == "rad/s"
    rows = [f"{k * 1000 * PERIOD_S!r},1500,2000,2.0,2.0" for k in range(5)]
    path = write_csv(tmp_path / "log.csv", "stamp_ms,i_l,curR,velL,velR", rows)
    run = read_wheel_csv(path, mapping, wheel_radius_m=profile.body.wheel_radius_m)
    assert run.time_s[1] == pytest.approx(PERIOD_S)
    assert run.current_a[0].tolist() == pytest.approx([1.5, 2.0])
    assert run.speed_mps[0, 0] == pytest.approx(2.0 * 0.13)
    with pytest.raises(DatasetFormatError, match="rad/s need the wheel radius"):
        read_wheel_csv(path, mapping)


def test_bad_mapping_names_the_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(DEFAULT_MAPPING.read_text().replace("gear_efficiency = 0.7", "gear_efficiency = 1.7"))
    with pytest.raises(DatasetFormatError, match=r"field 'current.gear_efficiency'"):
        load_mapping(path)


def test_load_dataset_counts_bad_files_and_reads_row_labels(tmp_path):
    write_csv(tmp_path / "ICE" / "pro_00.csv", HEADER, wheel_rows(40))
    write_csv(tmp_path / "ICE" / "pro_01.csv", HEADER, ["0.0,x,1,1,1", *wheel_rows(3)[1:]])
    write_csv(tmp_path / "SNOW" / "pro_00.csv", HEADER, wheel_rows(40))
    labelled = [f"{row}," + ("SNOW" if k < 20 else "") for k, row in enumerate(wheel_rows(30))]
    write_csv(tmp_path / "MIXED" / "pro_00.csv", HEADER + ",terrain", labelled)
    dataset = load_dataset(tmp_path, load_mapping())
    assert [r.run_id for r in dataset.runs] == ["ICE/pro_00", "SNOW/pro_00"]
    assert len(dataset.rejected) == 1 and "pro_01.csv: line 2, column 2 ('curL')" in dataset.rejected[0]
    assert dataset.terrains == ["ICE", "SNOW"]
    (mixed,) = dataset.mixed
    assert mixed.terrain is None and list(mixed.row_labels[18:22]) == ["SNOW", "SNOW", "", ""]
    assert np.all(np.diff(mixed.time_s) > 0)


def test_a_row_labelled_run_without_its_label_column_is_rejected_and_named(tmp_path):
    """A MIXED run whose label column is missing (a mapping naming the wrong column) has no truth to
    score: it is a rejected file naming the column, not a run that silently drops out."""
    write_csv(tmp_path / "ICE" / "pro_00.csv", HEADER, wheel_rows(40))
    write_csv(tmp_path / "MIXED" / "pro_00.csv", HEADER + ",surface", [f"{row},ICE" for row in wheel_rows(30)])
    dataset = load_dataset(tmp_path, load_mapping())
    assert dataset.mixed == []
    (rejected,) = dataset.rejected
    assert "MIXED/pro_00.csv: line 1: missing column(s) 'terrain'" in rejected


def test_max_runs_per_terrain_keeps_the_first_runs_and_refuses_counts_below_one(tmp_path, parse_error):
    for k in range(3):
        write_csv(tmp_path / "ICE" / f"pro_0{k}.csv", HEADER, wheel_rows(40))
    dataset = load_dataset(tmp_path, load_mapping(), max_runs_per_terrain=2)
    assert [r.run_id for r in dataset.runs] == ["ICE/pro_00", "ICE/pro_01"]
    with pytest.raises(ValueError, match="max_runs_per_terrain must be >= 1, got -1"):
        load_dataset(tmp_path, load_mapping(), max_runs_per_terrain=-1)  # [:-1] would drop only the last file
    assert "argument --max-runs-per-terrain: must be a whole number > 0, got '-1'" in parse_error(
        ["dataset", "evaluate", str(tmp_path), "--max-runs-per-terrain", "-1"])


def test_files_that_are_not_utf8_text_are_rejected_by_line_and_the_others_load(tmp_path):
    """A gzip or a Latin-1 export is one rejected file naming the line of its first undecodable byte."""
    good = write_csv(tmp_path / "SNOW" / "pro_00.csv", HEADER, wheel_rows(40)).read_text()
    (tmp_path / "ICE").mkdir()
    (tmp_path / "ICE" / "pro_00.csv").write_bytes(gzip.compress(good.encode()))
    latin1 = good.replace("0.31\n", "0.31 \xe9\n", 3).replace(" \xe9", "", 2)  # only the third row's é stays
    (tmp_path / "ICE" / "pro_01.csv").write_bytes(latin1.encode("latin-1"))
    dataset = load_dataset(tmp_path, load_mapping())
    assert [r.run_id for r in dataset.runs] == ["SNOW/pro_00"]
    gz, lat = dataset.rejected
    assert "ICE/pro_00.csv: line 1: not UTF-8 text (byte 0x8b at offset 1, gzip-compressed" in gz
    assert "ICE/pro_01.csv: line 4: not UTF-8 text (byte 0xe9" in lat


def test_a_field_beyond_the_csv_limit_is_rejected_with_its_line(tmp_path):
    rows = wheel_rows(10)
    rows[3] = f'{3 * PERIOD_S!r},1,1,"{"1" * 200_000}",1'
    with pytest.raises(DatasetFormatError, match=r"pro_00.csv: line 5: not a CSV row \(field larger than"):
        read_wheel_csv(write_csv(tmp_path / "pro_00.csv", HEADER, rows), load_mapping())


def test_a_utf8_byte_order_mark_is_not_part_of_the_first_column_name(tmp_path):
    path = tmp_path / "pro_00.csv"
    path.write_text("\n".join([HEADER, *wheel_rows(20)]) + "\n", encoding="utf-8-sig")
    assert path.read_bytes().startswith(b"\xef\xbb\xbftime,")
    run = read_wheel_csv(path, load_mapping())
    assert run.n_samples == 20 and run.time_s[1] == pytest.approx(PERIOD_S)
