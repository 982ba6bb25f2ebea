"""ccrig_train: CC-VAE / VAE models and training, goal-conditioned TD3, evaluation."""
