"""Reports rebuilt from MLflow: tables, figures and the report's claims tested."""
