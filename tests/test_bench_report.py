"""torchtrack.bench_report: the helpers every scripts/bench_*.py prints and writes with."""

import json
import time

from torchtrack.bench_report import machine_info, print_table, time_ms, write_json


def test_print_table_aligns_and_formats(capsys):
    print_table([{"case": "a", "ms": 1.23456}, {"case": "longer", "ms": 12345.6}], ["case", "ms", "missing"])
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["case", "ms", "missing"]
    assert set(lines[1].replace(" ", "")) == {"-"}
    assert lines[2].split() == ["a", "1.23"] and lines[3].split() == ["longer", "12346"]
    assert len({len(line.rstrip()) for line in lines[:2]}) == 1 and lines[2].index("1.23") == lines[0].index("ms")


def test_write_json_records_machine_and_command(tmp_path):
    path = write_json("unit", {"fit_time_s": 1.5}, tmp_path / "sub" / "unit.json")
    doc = json.loads(path.read_text())
    assert doc["stage"] == "unit" and doc["results"] == {"fit_time_s": 1.5}
    assert {"torch", "cpu_count", "platform", "load_average_1min"} <= set(doc["machine"])
    assert doc["command"] and doc["time_utc"].endswith("Z")
    assert not list(path.parent.glob("*.tmp*"))  # written atomically: no temp file left behind
    assert machine_info()["torch_threads"] >= 1


def test_time_ms_is_the_median():
    delays = iter([0.0] * 3 + [0.001, 0.1, 0.001, 0.001, 0.1])

    def fn():
        time.sleep(next(delays))

    ms = time_ms(fn, repeats=5, warmup=3)
    assert 0.9 < ms < 20.0  # the median of 1, 100, 1, 1, 100 ms, not the mean (40.6 ms)
