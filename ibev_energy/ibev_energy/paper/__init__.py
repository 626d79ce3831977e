"""The generated paper-reproduction report (``ibev-reproduce``): the printed matrices, the
closed-loop runs behind the tables and claims, the verdicts, the figures, the ensemble."""
