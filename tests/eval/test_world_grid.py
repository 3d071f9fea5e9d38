"""The benchmarks' Runner samples every world on the steps it is given (``--steps``), lone windows included."""

from cdgs_gen.eval.benchmarks.world_grid import WORLDS, Runner, single, world_grid_parser


def test_the_runner_samples_on_the_steps_it_is_given():
    own = Runner(lone=2)
    assert own.steps_of("panorama") == WORLDS["panorama"]["steps"]
    counts = {}
    for steps in (2, 4):
        runner = Runner(lone=2, steps=steps)
        assert runner.steps_of("panorama") == runner.steps_of("video") == steps
        counts[steps] = runner.run("panorama", 1, single("multidiffusion"), 1)["nfe"]
    # multidiffusion evaluates every window once per step: twice the steps, twice the evaluations
    assert counts[4] == 2 * counts[2] > 0


def test_the_world_grid_parser_takes_steps():
    parser = world_grid_parser("doc", "runs/x")
    assert parser.parse_args([]).steps is None
    assert parser.parse_args(["--steps", "28"]).steps == 28
