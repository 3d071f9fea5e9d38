"""cdgs_gen.pipelines: diffusers pipelines built on the CDGS core.

Installed from the top-level ``pipelines/`` folder.
"""
