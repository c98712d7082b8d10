"""What a run says: the summary table and report.html.
"""
