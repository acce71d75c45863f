"""Stage 1, curation: clean scans (:mod:`~dhmlite.curate.clean`), select a diverse pose
subset (:mod:`~dhmlite.curate.select`, :mod:`~dhmlite.curate.selection`), and build a rigged
template from a scan or a skinned glTF (:mod:`~dhmlite.curate.template`). The view bank
(``curate render``) is :mod:`dhmlite.render`'s.
"""
