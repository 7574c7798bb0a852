"""The paper's experiment as one command: stages, results and the report."""
