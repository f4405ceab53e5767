"""Synthetic scenes with ground truth, and SIMULATED 2D models that read it.

:func:`generate_scene` / :func:`write_scene` make a procedural tabletop room (a 3DGS PLY, cameras,
renders, ground-truth id maps, instance table, prompts; docs/SYNTH.md). The simulated grounder,
segmenter and mask source are EVALUATION TOOLS, not models: they read a view's ground truth (a
:class:`SimView`, i.e. ``realm.models.ViewContext``) and err under a documented, seeded error model
(docs/SIMULATED_MODELS.md), so that the 3D pipeline can be measured without weights.
"""

from realm.sim._concept import SimConceptConfig as SimConceptConfig
from realm.sim._concept import SimulatedConceptSegmenter as SimulatedConceptSegmenter
from realm.sim._concept import make_simulated_concept_segmenter as make_simulated_concept_segmenter
from realm.sim._gt import GroundTruth as GroundTruth
from realm.sim._gt import Instance as Instance
from realm.sim._gt import load_ground_truth as load_ground_truth
from realm.sim._gt import one_hot as one_hot
from realm.sim._latency import LatencySegmenter as LatencySegmenter
from realm.sim._masks import SimMaskConfig as SimMaskConfig
from realm.sim._masks import SimulatedMaskSource as SimulatedMaskSource
from realm.sim._masks import simulate_instance_masks as simulate_instance_masks
from realm.sim._models import SimGrounderConfig as SimGrounderConfig
from realm.sim._models import SimSegmenterConfig as SimSegmenterConfig
from realm.sim._models import SimulatedGrounder as SimulatedGrounder
from realm.sim._models import SimulatedSegmenter as SimulatedSegmenter
from realm.sim._models import SimView as SimView
from realm.sim._models import make_simulated_grounder as make_simulated_grounder
from realm.sim._models import make_simulated_segmenter as make_simulated_segmenter
from realm.sim._plugin import ground_truth_oracle as ground_truth_oracle
from realm.sim._plugin import read_ground_truth as read_ground_truth
from realm.sim._plugin import register as register
from realm.sim._plugin import segmenter_for as segmenter_for
from realm.sim._preview import write_contact_sheet as write_contact_sheet
from realm.sim._prompts import make_set_queries as make_set_queries
from realm.sim._scene_gen import PRESETS as PRESETS
from realm.sim._scene_gen import SynthConfig as SynthConfig
from realm.sim._scene_gen import SynthScene as SynthScene
from realm.sim._scene_gen import generate_scene as generate_scene
from realm.sim._scene_gen import write_scene as write_scene
from realm.sim._server import LatencyConfig as LatencyConfig
from realm.sim._server import LatencyServer as LatencyServer
from realm.sim._server import ServedSimGrounder as ServedSimGrounder
from realm.sim._server import ServerConfig as ServerConfig
from realm.sim._server import ground_truth_server as ground_truth_server
from realm.sim._trained import trained_track_config as trained_track_config
from realm.sim._trained import transfer_ground_truth as transfer_ground_truth
from realm.sim._trained import write_trained_track as write_trained_track
from realm.sim._trainlike import TrainLikeConfig as TrainLikeConfig
from realm.sim._trainlike import ground_truth_source as ground_truth_source
from realm.sim._trainlike import trainlike_scene as trainlike_scene
from realm.sim._trainlike import write_trainlike_scene as write_trainlike_scene

register()  # the 'sim' kind of realm.models' registry (also the entry point realm.models: sim)
