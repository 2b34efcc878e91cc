"""What a run states and writes: the metrics of its rows and fits, report.md/report.json and their figures, what
an audit can certify of them (``claims``), the MCAP log's set-up (metadata, artifacts, /tf) and CSV files. May
import ``runner.inputs``."""
