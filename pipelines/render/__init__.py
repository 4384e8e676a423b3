"""The render room: context choice, trajectories and pose math, the frame loop, frame sinks and video
writers, and the fly-through job that composes them (:mod:`pipelines.render.flythrough`)."""
