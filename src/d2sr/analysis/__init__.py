"""Analysis of finished and running runs, read from their run directories alone: learning
curves and the paper-style figures (`plots`), an experiment folder's results (`results`), the
statistics over seeds (`comparison`), what the switch did to each run (`measures`) and the
report.md that gathers them (`report`). `d2sr plot`, `d2sr report` and `d2sr experiment` call it.
"""
