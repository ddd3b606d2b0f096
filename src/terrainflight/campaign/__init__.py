"""Monte-Carlo campaigns on Dask: many seeded flights of varied missions, results kept as they finish.

See ``docs/campaign.md``. :func:`run_campaign` is what ``terrainflight campaign`` calls.
"""

from terrainflight.campaign.spec import FACTORS, CampaignSpec, RunSpec, load_campaign

__all__ = ["FACTORS", "CampaignSpec", "RunSpec", "load_campaign", "run_campaign"]


def __getattr__(name: str) -> object:
    # the runner imports Dask; load it only when asked for
    if name == "run_campaign":
        from terrainflight.campaign.runner import run_campaign

        return run_campaign
    raise AttributeError(name)
