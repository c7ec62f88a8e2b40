"""Campaigns: one scenario flown across drawn parameters, on one machine or a Dask cluster.

- `plan`: the [campaign] table, each run's draws and seed, its reproduction line;
- `draws`: the distributions and the named envelopes;
- `engine`: the Dask engine (a task is one flight, returning one row) and resuming;
- `results`: the rows, their journal and results.parquet;
- `summary`: pass rate, percentiles, worst runs, sensitivity, summary.md and plots.
"""

from fastrot.campaign.engine import KEEP, CampaignError, Outcome, run_campaign
from fastrot.campaign.plan import Campaign, RunSpec, is_campaign_file, load_campaign
from fastrot.campaign.summary import summarise, write_summary

__all__ = ["KEEP", "Campaign", "CampaignError", "Outcome", "RunSpec", "is_campaign_file", "load_campaign",
           "run_campaign", "summarise", "write_summary"]
