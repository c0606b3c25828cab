"""Report: result tables read from MLflow, and the dataset statistics table (the paper's Table 1)."""
