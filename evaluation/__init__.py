"""The paper's metrics, tables and figures on arrays (issue 6: not built yet)."""
