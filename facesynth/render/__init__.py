"""``facesynth render``: every image of a manifest rendered to the baked views at the cost of a 2D
warp (paper Sec. III-B, IV-B, V-A). One module per concern:

- `settings`: the schema (every setting's default, type, check and help) and `RenderSettings`;
- `stage`: the runner stage, the preview contact sheet and `run` (the command);
- `renderer`: per-item orchestration (`Renderer.render`: photo + landmarks -> views);
- `camera`: the input camera K^I [R | t] by PnP, per generic shape and for the mirrored photo;
- `targets`: which target poses and generic shapes an item's views use, and their names;
- `source`: the photo prepared once for every view (black-border fill, out-of-image fill);
- `prepared`: the tables prepared once per worker (the 3D points each context samples);
- `warp`: one view, the table's points projected with the input camera and sampled;
- `symmetry`, `frontalize`, `destreak`, `surface`: the touch-ups of a view and the per-table data they use;
- `jaw_side`, `hair_reach`: the per-photo choices on the borrowed side of the head (hair or skin behind
  the jaw, how far out the hair beside the temples and over the crown reaches);
- `aligned`: the in-plane aligned view;
- `landmark_index`: a job's landmarks, looked up by key in every worker;
- `outputs`: the output format (files or tar shards, index CSVs), its writers and readers;
- `native`: the optional C kernels (`kernels/*.c`) behind the one ``kernel`` switch.
"""

from .outputs import INDEX_COLUMNS, OutputReader, read_index, read_render_index
from .renderer import ItemRender, RenderedView, Renderer, load_tables
from .settings import SCHEMA, RenderSettings
from .stage import RenderStage, run, write_preview

__all__ = ["INDEX_COLUMNS", "SCHEMA", "ItemRender", "OutputReader", "RenderSettings", "RenderStage", "RenderedView",
           "Renderer", "load_tables", "read_index", "read_render_index", "run", "write_preview"]
