"""training: data pipeline, PPP-Net teacher, student, losses, differentiable rendering, train loops."""
