"""cdgs-gen: Compositional Diffusion with Guided Search for long panoramas and long videos on diffusers.

The core is domain-agnostic: it sees latents, window plans and one window-denoiser callable, never a UNet,
transformer or text encoder.
"""

from . import _quiet  # noqa: F401  (first: before anything imports diffusers)

__version__ = "0.1.0"

# Every name loads on first use (PEP 562), so that ``import cdgs_gen`` costs nothing: the command line installs its
# Ctrl-C / SIGTERM handlers before torch and diffusers load, and ``--help`` answers at once.
_NAMES = {
    "compositor": ["EvaluationStats", "WindowCompositor", "WindowRows"],
    "config": ["METHODS", "CDGSConfig"],
    "resolve": ["ResolvedSearch", "check_knobs_act", "resolve_search", "search_from_options"],
    "parallel": ["PARALLEL_MODES", "SearchGroup", "join_process_group", "leave_process_group"],
    "anchors": ["Anchors"],
    "population": ["SearchHooks", "SearchResult", "StepRecord", "score_candidates"],
    "pruning": ["aggregate_scores", "inversion_curvature", "refill_counts", "refill_index"],
    "resampling": [
        "ResamplingScheduler",
        "check_eta_supported",
        "check_scheduler_supported",
        "convert_model_output",
        "flow_sigma",
        "model_input_scale",
        "resample_count",
        "supported_scheduler_names",
    ],
    "search": ["guided_search"],
    "harmonization": ["harmonize"],
    "windows": ["WindowPlan", "plan_windows"],
    # the pipelines import diffusers' model code
    "pipelines.pipeline_cdgs_panorama": ["CDGSPanoramaPipeline"],
    "pipelines.pipeline_cdgs_panorama_xl": ["CDGSPanoramaXLPipeline"],
    "pipelines.pipeline_cdgs_flux_panorama": ["CDGSFluxPanoramaPipeline"],
    "pipelines.pipeline_cdgs_sd3_panorama": ["CDGSSD3PanoramaPipeline"],
    "pipelines.pipeline_cdgs_z_image_panorama": ["CDGSZImagePanoramaPipeline"],
    "pipelines.pipeline_cdgs_qwen_image_panorama": ["CDGSQwenImagePanoramaPipeline"],
    "pipelines.pipeline_cdgs_flux2_klein_panorama": ["CDGSFlux2KleinPanoramaPipeline"],
    "pipelines.pipeline_cdgs_flux2_panorama": ["CDGSFlux2PanoramaPipeline"],
    "pipelines.pipeline_cdgs_wan_long_video": ["CDGSWanLongVideoPipeline"],
    "pipelines.pipeline_cdgs_hunyuan_video15_long_video": ["CDGSHunyuanVideo15LongVideoPipeline"],
    "pipelines.pipeline_cdgs_ltx_long_video": ["CDGSLTXLongVideoPipeline"],
    "pipelines.pipeline_cdgs_long_video": ["CDGSLongVideoPipeline"],
}
_HOME = {name: module for module, names in _NAMES.items() for name in names}


def __getattr__(name: str):
    import importlib

    if name in _HOME:
        value = getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
        globals()[name] = value  # looked up once
        return value
    try:  # a submodule (``cdgs_gen.config`` after ``import cdgs_gen``), as before the names became lazy
        return importlib.import_module(f"{__name__}.{name}")
    except ModuleNotFoundError as error:
        if error.name != f"{__name__}.{name}":
            raise
    raise AttributeError(f"module 'cdgs_gen' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_HOME))


__all__ = [
    "CDGSFlux2KleinPanoramaPipeline",
    "CDGSFlux2PanoramaPipeline",
    "CDGSFluxPanoramaPipeline",
    "CDGSHunyuanVideo15LongVideoPipeline",
    "CDGSLTXLongVideoPipeline",
    "CDGSLongVideoPipeline",
    "CDGSPanoramaPipeline",
    "CDGSPanoramaXLPipeline",
    "CDGSQwenImagePanoramaPipeline",
    "CDGSSD3PanoramaPipeline",
    "CDGSWanLongVideoPipeline",
    "CDGSZImagePanoramaPipeline",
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
