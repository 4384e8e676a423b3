"""pipelines: end-to-end jobs over the model, in rooms (see pipelines/README.md).

``render`` (fly-through and its parts), ``training``, ``evaluation``, ``viewer``, and ``cli`` (argument
parsing only). Nothing in ``pointweave``, ``ingest`` or ``synth`` imports this package.
"""
