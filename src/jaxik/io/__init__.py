"""File formats: BVH (and, later, more). Plain numpy; nothing here is traced."""

from .bvh import BVHError as BVHError
from .bvh import format_bvh_string as format_bvh_string
from .bvh import load_bvh as load_bvh
from .bvh import parse_bvh_string as parse_bvh_string
from .bvh import save_bvh as save_bvh
