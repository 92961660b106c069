"""Flow datasets shipped with navrl (see README, "The flow dataset")."""
