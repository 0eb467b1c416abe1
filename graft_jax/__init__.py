"""spatial-graft: metric 3D grounding for flow-matching robot policies (JAX/Flax NNX)."""
