"""The evaluation room: the paper's eval protocol, the baselines, metrics, consistency sweeps, the
speed/accuracy bench, and the plots they draw."""
