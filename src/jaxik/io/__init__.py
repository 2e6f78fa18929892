"""File formats: BVH, the paper's .ikf/.ikm, glTF 2.0, meshes through trimesh, displacement
layers.

Plain numpy (trimesh for plain meshes): nothing here is traced.
"""

from ._binary import FormatError as FormatError
from ._bvh_spec import rotation_axes as rotation_axes
from .bvh import BVHChunks as BVHChunks
from .bvh import BVHError as BVHError
from .bvh import BVHWriter as BVHWriter
from .bvh import format_bvh_string as format_bvh_string
from .bvh import iter_bvh as iter_bvh
from .bvh import load_bvh as load_bvh
from .bvh import parse_bvh_string as parse_bvh_string
from .bvh import save_bvh as save_bvh
from .gltf import GltfChunks as GltfChunks
from .gltf import iter_gltf as iter_gltf
from .gltf import load_gltf as load_gltf
from .gltf import save_gltf as save_gltf
from .ikf import IKFChunks as IKFChunks
from .ikf import iter_ikf as iter_ikf
from .ikf import load_ikf as load_ikf
from .ikf import save_ikf as save_ikf
from .ikm import load_ikm as load_ikm
from .ikm import save_ikm as save_ikm
from .layers import load_layer as load_layer
from .layers import save_layer as save_layer
from .meshfile import load_character as load_character
from .meshfile import load_mesh as load_mesh
from .meshfile import save_character as save_character
from .meshfile import save_mesh as save_mesh
