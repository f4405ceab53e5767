"""The REALM agent: LMSeg on single views and global-to-local spatial grounding."""

from realm.agent._agent import Agent, read_ground_truth
from realm.agent._config import QueryConfig
from realm.agent._lmseg import LMSegResult, ground_views, id_under_mask, lmseg
from realm.agent._oracle import GroundTruthOracle, GroundTruthSource, ground_truth_oracle
from realm.agent._query import QueryEngine, QueryResult
from realm.agent._set_query import SetQueryResult, SetTarget
from realm.agent._sets import SetConfig, set_vote, wants_many

__all__ = [
    "Agent",
    "GroundTruthOracle",
    "GroundTruthSource",
    "LMSegResult",
    "QueryConfig",
    "QueryEngine",
    "QueryResult",
    "ground_truth_oracle",
    "ground_views",
    "id_under_mask",
    "lmseg",
    "read_ground_truth",
    "SetConfig",
    "SetQueryResult",
    "SetTarget",
    "set_vote",
    "wants_many",
]
