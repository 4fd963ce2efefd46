"""The paper's experiment (Sec. VI-B) end to end: the sweep, its results, the report and the figures."""
