"""The applications: the command line, collection, the paper's experiments, bench, report, figures."""
