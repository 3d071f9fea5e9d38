"""The one configuration resolution (cdgs_gen.config): its precedence, the method's own population by either route,
num_outputs honoured or refused, and the knob table checked against the search itself: a knob the table says acts
changes the toy chain's result, one it says has no effect leaves it bit-identical."""

import pytest
import torch
from diffusers import DDIMScheduler
from helpers import make_scheduler
from tqdm.auto import tqdm

from cdgs_gen import CDGSConfig, ResamplingScheduler, SearchHooks, WindowCompositor, guided_search, plan_windows
from cdgs_gen.resolve import SEARCH_KNOBS, explicit_fields, knob_inaction, resolve_search, search_from_options
from cdgs_gen.toy import ToyChain


def test_the_call_wins_over_search_which_wins_over_the_preset():
    search = CDGSConfig(method="resample", num_candidates=3, elite_fraction=0.5)
    assert resolve_search(None).config == CDGSConfig.panorama()
    assert resolve_search(search).config.method == "resample"
    resolved = resolve_search(search, method="cdgs", num_candidates=5, knobs={"elite_fraction": 0.25})
    assert (resolved.method, resolved.config.population, resolved.config.elite_fraction) == ("cdgs", 5, 0.25)
    assert resolve_search(search, knobs={"elite_fraction": None}).config.elite_fraction == 0.5  # None: not set


@pytest.mark.parametrize("method", ["multidiffusion", "spotdiffusion", "sequential", "resample"])
def test_a_baseline_has_the_same_population_by_method_or_by_config(method):
    by_name = resolve_search(None, method=method).config
    by_config = resolve_search(CDGSConfig(method=method)).config
    assert by_name.population == by_config.population == 1
    assert not by_name.scores_final() and not by_config.scores_final()  # no hidden ranking of four candidates
    assert resolve_search(None, method="cdgs", num_outputs=6).config.population == 6  # cdgs grows to hold them


def test_num_outputs_in_a_search_is_honoured_or_refused():
    assert resolve_search(CDGSConfig(num_outputs=3)).config.num_outputs == 3
    assert resolve_search(CDGSConfig(num_outputs=3), num_outputs=3).config.num_outputs == 3
    with pytest.raises(ValueError, match=r"`num_images_per_prompt`=2 and `search.num_outputs`=3 disagree"):
        resolve_search(CDGSConfig(num_outputs=3), num_outputs=2, outputs_name="num_images_per_prompt")


def test_syncdiffusion_is_recorded_as_itself_and_needs_its_guidance():
    config = resolve_search(None, method="syncdiffusion").config
    assert config.method == "syncdiffusion" and config.effective_composition == "overlap"
    scheduler = make_scheduler(DDIMScheduler, steps=4)
    chain = ToyChain(4)
    with pytest.raises(ValueError, match="syncdiffusion.*guidance"):
        guided_search(
            chain.denoiser(scheduler.alphas_cumprod),
            torch.randn(1, 4),
            ResamplingScheduler(scheduler),
            WindowCompositor({1: plan_windows(4, 2, 1)}),
            config,
        )


def test_an_unknown_method_or_field_is_refused_by_name():
    with pytest.raises(ValueError, match="`method` must be one of"):
        resolve_search(None, method="nope")
    with pytest.raises(ValueError, match="no field 'windowz'"):
        search_from_options(None, {"windowz": "3"})
    with pytest.raises(ValueError, match="`preset` must be one of"):
        search_from_options("paper", {})


def test_search_options_read_json_values_and_record_what_differs():
    config = search_from_options("paper_panorama", {"inversion_steps": "null", "composition": "overlap"})
    assert config.inversion_steps is None and config.num_candidates == 10
    assert search_from_options(None, {"resample_between": "[0.2, 0.6]"}).resample_between == (0.2, 0.6)
    recorded = explicit_fields(config)
    assert recorded["num_candidates"] == 10 and recorded["inversion_steps"] is None and "eta" not in recorded
    assert CDGSConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in recorded.items()}) == config


# -- the knob table, checked against the search ----------------------------------------------------------------------

CONFIGS = {  # every composition, each method
    "cdgs sequential (default)": CDGSConfig(num_candidates=4),
    "cdgs overlap": CDGSConfig(num_candidates=4, composition="overlap", max_resample=2, inversion_steps=None),
    "resample": CDGSConfig(method="resample", num_candidates=1, max_resample=2),
    "multidiffusion x3": CDGSConfig(method="multidiffusion", num_candidates=3),
    "sequential": CDGSConfig(method="sequential", num_candidates=1),
    "spotdiffusion": CDGSConfig(method="spotdiffusion", num_candidates=1),
}
MOVES = {"elite_fraction": 0.75, "max_resample": 4, "exploration_end": 0.0, "pruning_end": 0.95}


def _toy(config: CDGSConfig) -> torch.Tensor:
    """The whole finished population (every candidate returned), so a change to any survivor shows."""
    config = config.replace(num_outputs=config.population)
    scheduler = make_scheduler(DDIMScheduler, steps=10)
    chain = ToyChain(12)
    latents = torch.randn(config.population, 12, generator=torch.Generator().manual_seed(3))
    result = guided_search(
        chain.denoiser(scheduler.alphas_cumprod),
        latents,
        ResamplingScheduler(scheduler),
        WindowCompositor({1: plan_windows(12, 2, 1)}),
        config,
        generator=torch.Generator().manual_seed(5),
        hooks=SearchHooks(progress_bar=lambda total: tqdm(total=total, disable=True)),
    )
    return result.latents


@pytest.mark.parametrize("name", list(MOVES))
@pytest.mark.parametrize("where", list(CONFIGS))
def test_the_knob_table_says_what_the_search_does(name, where):
    config = CONFIGS[where]
    moved = config.replace(**{name: MOVES[name]})
    same = torch.equal(_toy(config), _toy(moved))
    reason = knob_inaction(config, name)
    if reason is None:
        assert not same, f"{name} is said to act under {where}, but the result did not change"
    else:
        assert same, f"{name} is said to have no effect under {where} ({reason}), but the result changed"
        with pytest.raises(ValueError, match=f"`{name}`=.* has no effect"):
            resolve_search(config, knobs={name: MOVES[name]})


def test_inversion_fraction_acts_only_without_a_fixed_inversion_length():
    fixed = CDGSConfig(num_candidates=4, composition="overlap")  # inversion_steps=4: the default
    assert knob_inaction(fixed, "inversion_fraction") is not None
    assert torch.equal(_toy(fixed), _toy(fixed.replace(inversion_fraction=0.9)))
    free = fixed.replace(inversion_steps=None)
    assert knob_inaction(free, "inversion_fraction") is None
    assert not torch.equal(_toy(free.replace(inversion_fraction=0.2)), _toy(free.replace(inversion_fraction=0.9)))
    assert set(SEARCH_KNOBS) == {*MOVES, "inversion_fraction"}
