"""synth: the project's own procedural multi-view scene generator (training data, test scenes, the
demo's photos).

:mod:`synth.scenes` samples a scene and its posed views (:func:`synth.scenes.generate_sample`,
:func:`synth.scenes.write_scene`, :func:`synth.scenes.write_photo_folder`); :mod:`synth.raycast`
ray-casts its analytic primitives, :mod:`synth.cameras` builds the rigs, :mod:`synth.textures` the
texture bank, :mod:`synth.photometric` the camera effects. Imports ``pointweave`` only (never
``ingest`` or ``pipelines``).
"""
