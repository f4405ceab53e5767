"""Suite-wide test settings."""

import torch

# The suite runs as `pytest -n 2` on 2 cores: one torch thread per worker avoids oversubscription,
# which makes many medium-sized CPU ops 5-100x slower on a busy machine.
torch.set_num_threads(1)
