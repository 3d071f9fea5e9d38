"""cdgs-gen: Compositional Diffusion with Guided Search for long panoramas and long videos on diffusers.

The core is domain-agnostic: it sees latents, window plans and one window-denoiser callable, never a UNet,
transformer or text encoder.
"""

from . import _quiet  # noqa: F401  (first: before anything imports diffusers)
from .compositor import EvaluationStats, WindowCompositor, WindowRows
from .config import METHODS, CDGSConfig, ResolvedSearch, check_knobs_act, resolve_search, search_from_options
from .parallel import PARALLEL_MODES, SearchGroup, join_process_group, leave_process_group
from .population import Anchors, SearchHooks, SearchResult, StepRecord, score_candidates
from .pruning import aggregate_scores, inversion_curvature, refill_counts, refill_index
from .resampling import (
    ResamplingScheduler,
    check_eta_supported,
    check_scheduler_supported,
    convert_model_output,
    flow_sigma,
    model_input_scale,
    resample_count,
    supported_scheduler_names,
)
from .search import guided_search
from .sequential import harmonize
from .windows import WindowPlan, plan_windows

__version__ = "0.1.0"

# The pipelines import diffusers' model code; they load on first use so that importing the core stays light.
_PIPELINES = {
    "CDGSPanoramaPipeline": "cdgs_gen.pipelines.pipeline_cdgs_panorama",
    "CDGSPanoramaXLPipeline": "cdgs_gen.pipelines.pipeline_cdgs_panorama_xl",
    "CDGSFluxPanoramaPipeline": "cdgs_gen.pipelines.pipeline_cdgs_flux_panorama",
    "CDGSSD3PanoramaPipeline": "cdgs_gen.pipelines.pipeline_cdgs_sd3_panorama",
    "CDGSWanLongVideoPipeline": "cdgs_gen.pipelines.pipeline_cdgs_wan_long_video",
    "CDGSLTXLongVideoPipeline": "cdgs_gen.pipelines.pipeline_cdgs_ltx_long_video",
    "CDGSLongVideoPipeline": "cdgs_gen.pipelines.pipeline_cdgs_long_video",
}


def __getattr__(name: str):
    if name in _PIPELINES:
        import importlib

        return getattr(importlib.import_module(_PIPELINES[name]), name)
    raise AttributeError(f"module 'cdgs_gen' has no attribute {name!r}")


__all__ = [
    "CDGSFluxPanoramaPipeline",
    "CDGSLTXLongVideoPipeline",
    "CDGSLongVideoPipeline",
    "CDGSPanoramaPipeline",
    "CDGSPanoramaXLPipeline",
    "CDGSSD3PanoramaPipeline",
    "CDGSWanLongVideoPipeline",
    "METHODS",
    "PARALLEL_MODES",
    "Anchors",
    "CDGSConfig",
    "ResolvedSearch",
    "EvaluationStats",
    "ResamplingScheduler",
    "SearchGroup",
    "SearchHooks",
    "SearchResult",
    "StepRecord",
    "WindowCompositor",
    "WindowPlan",
    "WindowRows",
    "aggregate_scores",
    "check_knobs_act",
    "check_eta_supported",
    "check_scheduler_supported",
    "convert_model_output",
    "flow_sigma",
    "model_input_scale",
    "guided_search",
    "harmonize",
    "inversion_curvature",
    "join_process_group",
    "leave_process_group",
    "plan_windows",
    "refill_counts",
    "refill_index",
    "resample_count",
    "resolve_search",
    "score_candidates",
    "search_from_options",
    "supported_scheduler_names",
    "__version__",
]
