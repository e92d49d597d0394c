"""The evaluation harness: interaction sweeps, paired statistics, stored results, reports and figures."""
