"""What the rig processes' fork server loads once, before it forks any rig.

Importing the rig's modules and building one rig loads the compiled tick and fills the
gait's caches (about half a second); done here, every rig forked afterwards starts in
milliseconds.
"""

from app.server.rig_process import child  # noqa: F401 -- the rig process's entry point
from exo_core.rig.rig import Rig

Rig().tick()
