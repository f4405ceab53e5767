"""The REALM agent: LMSeg on single views and global-to-local spatial grounding."""

from realm.agent._agent import Agent
from realm.agent._config import QueryConfig
from realm.agent._lmseg import LMSegResult, id_under_mask, lmseg
from realm.agent._oracle import GroundTruthOracle, GroundTruthSource
from realm.agent._query import QueryEngine, QueryResult
from realm.agent._robust import spatial_core as spatial_core
from realm.agent._set_query import SetQueryResult, SetTarget
from realm.agent._sets import SetConfig, set_vote, wants_many

__all__ = [
    "spatial_core",
    "Agent",
    "GroundTruthOracle",
    "GroundTruthSource",
    "LMSegResult",
    "QueryConfig",
    "QueryEngine",
    "QueryResult",
    "id_under_mask",
    "lmseg",
    "SetConfig",
    "SetQueryResult",
    "SetTarget",
    "set_vote",
    "wants_many",
]
