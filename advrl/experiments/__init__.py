"""The paper's tables and figures from sweep outputs: `python -m advrl.experiments.<tables|fig3|fig4|benchmark> ...` (or `python experiments/<script>.py` in a checkout)."""
