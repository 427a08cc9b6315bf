"""``benchmarks.e2e --sim-extra``: a sim TOML laid over the profile, checked before any run."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks import e2e


@pytest.mark.parametrize(("text", "says"), [
    ("[world.magazine]\nwafers = 3\n", "[world.magazine] is written by the benchmark"),
    ("[world.place\nenabled = false\n", "--sim-extra"),
])
def test_a_bad_sim_extra_is_refused_before_any_run(tmp_path: Path, text: str, says: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    extra = tmp_path / "extra.toml"
    extra.write_text(text)
    with pytest.raises(SystemExit) as stop:
        e2e.main(["--sim-extra", str(extra), "--out", str(tmp_path / "out")])
    assert stop.value.code == 2
    assert says in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
