"""Validation / training split of the project's real training captures, by whole capture.

The captures are posed by ``scripts/ingest_train.py`` (the project's own pycolmap ingest), which writes
the per-capture registration table the choices below rest on. No photo of a ``VALIDATION`` capture is
ever used for training. The real-data figures are on ``VALIDATION`` plus the five evaluation sets
(Middlebury templeRing and templeSparseRing: object rings; fox: a phone video; LLFF fern:
forward-facing; sacre_coeur: Flickr photos), so the validation set needs none of those kinds twice.

Validation (one capture per kind the issue names; among the captures of a kind, the one that
registered best, as long as the kind keeps enough training data):

- ``otter`` (object): an otter plush, 39/39 photos registered (0.56 px mean reprojection error), a
  full capture of a single object of mid size. Of the ten object captures, the 59-100 photo ones
  (mouse, juice_box, beer_can, paper_cup, coke_can) carry more training data, the 8-11 photo ones
  (cake, kermit, et_toy) are too small to validate on; otter sits between.
- ``fountain_p11`` (facade): the Strecha fountain, 11/11 registered with the lowest reprojection
  error of all captures (0.24 px) and 4.8 k points: calibrated-quality poses, a standard benchmark.
  The two other facades (gerrard_hall, south_building, 100 photos each) stay for training.
- ``desk_corner`` (indoor): a desk and room corner, 29/29 registered (0.71 px). bonsai registered
  better (100/100, 0.36 px) but is the largest, richest indoor capture (360°, 35.6 k points) and
  dorm_room registered only 76/100, so bonsai is worth more as training data.
- ``aerial_building`` (aerial): a building seen from a drone, the only aerial capture
  (giza_rooftop is a walk on a rooftop terrace, ground-level). Only 4 of its 9 photos register with
  the default ingest (wide drone baselines, low-resolution frames); it is validated on those 4 (see
  the ingest table) and no aerial capture is left for training.

``EXCLUDED``: captures with fewer than 3 registered views cannot give 2 context views and a target;
they are in neither split until they register better (cake: 2/8; a CO3D-style 360° object ring, 8
views far apart on a textureless plate).
"""

from __future__ import annotations

__all__ = ["VALIDATION", "TRAINING", "EXCLUDED", "CAPTURES"]

VALIDATION = ("otter", "fountain_p11", "desk_corner", "aerial_building")

TRAINING = (
    "et_toy", "statue", "kermit", "llff_flower", "mouse", "juice_box", "beer_can", "paper_cup",
    "bonsai", "coke_can", "dorm_room", "gerrard_hall", "giza_rooftop", "south_building",
)

EXCLUDED = ("cake",)

CAPTURES = VALIDATION + TRAINING + EXCLUDED
