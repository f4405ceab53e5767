"""2D model adapters behind two protocols, ``Grounder`` (sentence -> box) and ``BoxSegmenter``
(box -> mask), all built from one spec syntax (``_spec.py``: ``http(s)://HOST[:PORT][/PATH][#MODEL]``,
``qwen:DIR``, ``qwen3:DIR``, ``sam:DIR``, ``sam3:DIR``, a folder, or ``KIND[:...]`` of a registered plugin) by
:func:`build_grounder`, :func:`build_segmenter` and :func:`build_chat_client`, which look the spec's
kind up in one registry (:func:`register_model`; ``_registry.py`` says how a plugin registers).

Real adapters: an OpenAI-compatible chat-completions client (grounding and text prompts), a local
Qwen2.5-VL and Qwen3-VL, SAM / SAM 2 box segmentation and automatic masks, SAM 3 (box prompts through
its tracker, concept prompts through its detector). Simulated models (evaluation tools, a plugin above
the core) say so with ``simulated = True`` and get a view's ground truth only through
:class:`ViewContext`.
"""

# Per-query accounting of model calls (calls, rounds, images, tokens, stage times).
from realm.models._accounting import ModelCall as ModelCall
from realm.models._accounting import QueryAccounting as QueryAccounting
from realm.models._accounting import book_stage as book_stage
from realm.models._accounting import record_call as record_call

# Concept segmentation (a noun phrase -> every instance: SAM 3, the simulated concept segmenter).
from realm.models._concept import ConceptGrounder as ConceptGrounder
from realm.models._concept import ConceptInstance as ConceptInstance
from realm.models._concept import ConceptMasks as ConceptMasks
from realm.models._concept import ConceptSegmenter as ConceptSegmenter
from realm.models._concept import answers_concepts as answers_concepts
from realm.models._concept import segment_concept_many as segment_concept_many

# One spec syntax for every model ('sim[:k=v,..]', http(s)://..., 'qwen:DIR', 'sam:DIR' or a folder).
from realm.models._factory import build_chat_client as build_chat_client
from realm.models._factory import build_grounder as build_grounder
from realm.models._factory import build_model as build_model
from realm.models._factory import build_segmenter as build_segmenter
from realm.models._frames import QWEN_MAX_PIXELS as QWEN_MAX_PIXELS
from realm.models._frames import QWEN_MIN_PIXELS as QWEN_MIN_PIXELS

# MLLM grounding: box frames, prompt, tolerant reply parser, OpenAI-compatible HTTP backend.
from realm.models._frames import BoxFrame as BoxFrame
from realm.models._frames import frame_for_model as frame_for_model
from realm.models._frames import from_model_frame as from_model_frame
from realm.models._frames import model_input_size as model_input_size
from realm.models._frames import qwen_image_tokens as qwen_image_tokens
from realm.models._frames import smart_resize as smart_resize
from realm.models._frames import to_model_frame as to_model_frame
from realm.models._openai import OpenAIGrounder as OpenAIGrounder
from realm.models._openai import OpenAIGrounderConfig as OpenAIGrounderConfig
from realm.models._parse import json_objects as json_objects
from realm.models._parse import parse_grounding as parse_grounding
from realm.models._parse import parse_multi_grounding as parse_multi_grounding
from realm.models._prompt import box_key as box_key
from realm.models._prompt import grounding_response_format as grounding_response_format
from realm.models._prompt import grounding_system_prompt as grounding_system_prompt
from realm.models._prompt import multi_grounding_response_format as multi_grounding_response_format
from realm.models._prompt import multi_grounding_system_prompt as multi_grounding_system_prompt

# Local transformers adapters (SAM / SAM 2 / SAM 3 segmenters, automatic and concept masks, Qwen2.5-VL and
# Qwen3-VL grounders).
from realm.models._qwen3_local import Qwen3VLGrounder as Qwen3VLGrounder
from realm.models._qwen_local import QwenImagePatcher as QwenImagePatcher
from realm.models._qwen_local import QwenLocalConfig as QwenLocalConfig
from realm.models._qwen_local import QwenVLGrounder as QwenVLGrounder
from realm.models._registry import BuildContext as BuildContext
from realm.models._registry import Registration as Registration
from realm.models._registry import model_choices as model_choices
from realm.models._registry import register_ground_truth as register_ground_truth
from realm.models._registry import register_model as register_model
from realm.models._registry import registration as registration
from realm.models._registry import scene_ground_truth as scene_ground_truth
from realm.models._resize import ResizeLongestSide as ResizeLongestSide
from realm.models._sam import SamBoxSegmenter as SamBoxSegmenter
from realm.models._sam import SamImageState as SamImageState
from realm.models._sam import SamSegmenterConfig as SamSegmenterConfig
from realm.models._sam3 import Sam3ConceptSegmenter as Sam3ConceptSegmenter
from realm.models._sam3 import Sam3Segmenter as Sam3Segmenter
from realm.models._sam3 import Sam3TrackerSegmenter as Sam3TrackerSegmenter
from realm.models._sam3 import sam3_instance_masks as sam3_instance_masks
from realm.models._sam_amg import AmgConfig as AmgConfig
from realm.models._sam_amg import AmgMask as AmgMask
from realm.models._sam_amg import SamAutomaticMaskGenerator as SamAutomaticMaskGenerator
from realm.models._sam_amg import box_nms as box_nms
from realm.models._sam_amg import masks_to_instance_ids as masks_to_instance_ids
from realm.models._sam_amg import remove_small_regions as remove_small_regions
from realm.models._sam_amg import sam_instance_masks as sam_instance_masks
from realm.models._spec import ModelSpec as ModelSpec
from realm.models._spec import is_simulated as is_simulated
from realm.models._spec import key_values as key_values
from realm.models._spec import parse_spec as parse_spec
from realm.models._spec import spec_options as spec_options

# Shared types of every 2D model adapter.
from realm.models._types import BoxMask as BoxMask
from realm.models._types import BoxSegmenter as BoxSegmenter
from realm.models._types import BoxXYXY as BoxXYXY
from realm.models._types import GroundedBox as GroundedBox
from realm.models._types import Grounder as Grounder
from realm.models._types import Grounding as Grounding
from realm.models._types import InstanceMasks as InstanceMasks
from realm.models._types import MultiGrounder as MultiGrounder
from realm.models._types import MultiGrounding as MultiGrounding
from realm.models._types import ViewContext as ViewContext
from realm.models._types import aground_many as aground_many
from realm.models._types import aground_multi_many as aground_multi_many
from realm.models._types import box_iou_xyxy as box_iou_xyxy
from realm.models._types import ground_many as ground_many
from realm.models._types import ground_multi_many as ground_multi_many
