"""The applications: what a user runs. ``cdgs-gen`` (:mod:`cdgs_gen.apps.cli`), its web page
(:mod:`cdgs_gen.apps.app`) and the manifest format they write and ``cdgs-eval`` reads (:mod:`cdgs_gen.apps.manifest`).

They sit on the pipelines and the core; nothing below imports them.
"""
