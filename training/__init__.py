"""Training: scene synthesis and the unrolled loop."""
