"""realm.models."""

# Local transformers adapters (SAM / SAM 2 segmenter, automatic masks, Qwen2.5-VL grounder).
from realm.models._qwen_local import QwenImagePatcher as QwenImagePatcher
from realm.models._qwen_local import QwenLocalConfig as QwenLocalConfig
from realm.models._qwen_local import QwenVLGrounder as QwenVLGrounder
from realm.models._resize import ResizeLongestSide as ResizeLongestSide
from realm.models._sam import SamBoxSegmenter as SamBoxSegmenter
from realm.models._sam import SamImageState as SamImageState
from realm.models._sam import SamSegmenterConfig as SamSegmenterConfig
from realm.models._sam_amg import AmgConfig as AmgConfig
from realm.models._sam_amg import AmgMask as AmgMask
from realm.models._sam_amg import SamAutomaticMaskGenerator as SamAutomaticMaskGenerator
from realm.models._sam_amg import box_nms as box_nms
from realm.models._sam_amg import masks_to_instance_ids as masks_to_instance_ids
from realm.models._sam_amg import remove_small_regions as remove_small_regions
from realm.models._sam_amg import sam_instance_masks as sam_instance_masks
