"""LSM Inspector application layer: CLI, web server, viser viewer, figures and reports."""
