"""The HTML report: one page that shows the figures, the table and how to reproduce them."""
