"""PointWeave: feed-forward novel-view synthesis with an explicit point interface.

The model and its camera geometry. This package imports neither ``ingest`` nor
``pipelines``: data flows ingest -> Scene -> pointweave -> pipelines.
"""

__version__ = "0.1.0"
