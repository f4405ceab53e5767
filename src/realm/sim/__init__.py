"""realm.sim."""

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
