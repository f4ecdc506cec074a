"""Studies built on the engines: the paper's case study (``paper_case``)."""
