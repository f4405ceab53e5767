"""realm.sim."""

from realm.sim._masks import SimMaskConfig as SimMaskConfig
from realm.sim._masks import SimulatedMaskSource as SimulatedMaskSource
from realm.sim._masks import simulate_instance_masks as simulate_instance_masks
