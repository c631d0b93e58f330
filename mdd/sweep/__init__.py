"""Schedule search: Optuna search spaces, trials on Ray workers, MLflow tracking."""
