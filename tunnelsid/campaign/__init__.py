"""Campaigns: the campaign file, the runner with its durable journal, resume, re-reduction.

    from tunnelsid.campaign import run_campaign
    result = run_campaign("designs/demo.toml", "out/campaign")      # -> CampaignResult
    ds = result.dataset                                              # == tunnelsid.load(...)

``reduce_campaign(DIR)`` re-reduces a folder from its raw samples (``tunnelsid reduce DIR``).
"""

from .config import CampaignConfig, load_campaign
from .journal import Journal
from .reduction import reduce_campaign
from .runner import CampaignResult, run_campaign

__all__ = [
    "CampaignConfig",
    "CampaignResult",
    "Journal",
    "load_campaign",
    "reduce_campaign",
    "run_campaign",
]
