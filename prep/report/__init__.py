"""What a run says: the typed records of report.json (and its schema), the summary table
and report.html.
"""
