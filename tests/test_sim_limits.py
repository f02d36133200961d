"""The simulator's limits live in pipeline.sim; a crowded canopy says how many fruit found no room."""
from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

# a crown too small for 20 fruit this big (semi-axes 12 / 10 cm): 14 fit, quickly (one view)
CROWDED = dict(n_fruits=20, n_views=1, semi_axes=(0.12, 0.10), scale=0.05)
CROWDED_WARNING = "canopy: placed 14 of 20 fruit (no room for 6 more without overlap)"


def test_limits_are_the_simulators_and_the_commands_use_them():
    import pipeline.commands.simulate as simulate_command
    import pipeline.demo as demo
    import pipeline.sim as sim
    from pipeline.sim import limits

    assert (sim.MAX_FRUITS, sim.MAX_VIEWS, sim.SCALE_RANGE) == (500, 200, (0.05, 4.0))
    assert sim.check_numbers is limits.check_numbers is simulate_command.check_numbers
    assert {"MAX_FRUITS", "MAX_VIEWS", "SCALE_RANGE", "check_numbers"} <= set(sim.__all__)
    with pytest.raises(sim.SimulationError, match="--fruits 501: must be at most 500"):
        sim.check_numbers(0, 501, None, None, sim.SimulationError)
    with pytest.raises(demo.DemoError, match="DemoConfig.scale 5.0: must be between 0.05 and 4"):
        demo.check_config(0, demo.DemoConfig(scale=5.0))


def test_the_cli_parser_does_not_load_the_renderer():
    # the limits moved into pipeline.sim: building the parsers (--help) must still not import OpenCV
    code = ("import sys; from pipeline.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('cv2', 'numpy', 'pipeline.sim.render', 'pipeline.sim.scenarios') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_a_crowded_canopy_records_the_fruit_it_could_not_place():
    from pipeline.sim import build_scenario, describe, shortfall_warning

    spec = build_scenario("canopy", 0, **CROWDED)
    assert spec.n_fruits_requested == 20 and len(spec.scene.fruits) == 14 == len(spec.ground_truth)
    assert spec.fruit_shortfall == 6
    assert shortfall_warning(spec) == CROWDED_WARNING
    assert "14 of 20 fruits (no room for 6 more without overlap)" in describe(spec)
    # the placement itself is unchanged (seeded sessions stay identical)
    assert spec.scene.fruits[0].center.tolist() == pytest.approx(
        [0.23794255829863886, 1.0946312461594403, 1.3914318664666179], abs=1e-12)


def test_a_canopy_that_holds_all_its_fruit_warns_of_nothing():
    from pipeline.sim import build_scenario, describe, shortfall_warning

    spec = build_scenario("canopy", 0, n_views=1, scale=0.05)
    assert spec.n_fruits_requested == 32 == len(spec.scene.fruits) and spec.fruit_shortfall == 0
    assert shortfall_warning(spec) is None and ", 32 fruits," in describe(spec)
    exp = build_scenario("exp2", 0, n_views=1, scale=0.05)
    assert exp.n_fruits_requested is None and exp.fruit_shortfall == 0 and shortfall_warning(exp) is None


def test_simulate_warns_on_stderr_when_the_canopy_is_short_of_fruit(tmp_path, capsys):
    from pipeline.cli import main

    root = tmp_path / "s"  # fruit of 12 / 10 cm crowd the crown
    assert main(["simulate", "--scenario", "canopy", "--fruits", "20", "--views", "1", "--scale", "0.05",
                 "--fruit-size", ",".join(str(x) for x in CROWDED["semi_axes"]), "--out", str(root)]) == 0
    captured = capsys.readouterr()
    assert f"warning: {CROWDED_WARNING}\n" in captured.err
    assert "14 of 20 fruits (no room for 6 more without overlap)" in captured.out
    assert len((root / "ground_truth.csv").read_text().strip().splitlines()) == 1 + 14
    meta = yaml.safe_load((root / "simulation.yaml").read_text())
    assert "14 of 20 fruits" in meta["description"]  # library callers of simulate_session see it too


@pytest.mark.parametrize("text,why", [("44.5,37.5", "not millimetres"), ("0.03", "two comma-separated"),
                                      ("0.03,abc", "two comma-separated"), ("0.03,nan", "0.005-0.25 m")])
def test_simulate_refuses_a_fruit_size_it_cannot_mean(tmp_path, capsys, text, why):
    from pipeline.cli import main

    with pytest.raises(SystemExit) as info:
        main(["simulate", "--scenario", "exp2", "--fruit-size", text, "--out", str(tmp_path / "s")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--fruit-size" in err and why in err and not (tmp_path / "s").exists()
