"""File formats: scenes, sequences, manifests, images, volumes and safe writing.

Every file drrreg reads or writes goes through this package, so a format is
defined once.  `drrreg.io.files` holds the one atomic-write / durable-append
implementation that every writer uses.
"""
