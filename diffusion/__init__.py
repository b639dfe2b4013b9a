"""The TetraDiffusion model on the A15 grid.

- `config`: ModelConfig and its presets (toy, paper128, paper192)
- `neighbors`: direction-binned neighbour tables (self + 15 bins) and kNN tables between levels
- `hierarchy`: the multi-resolution levels with their tables, cached (`build_hierarchy`)
- `tetraconv`: TetraConv (one gather, one matmul), strided / transposed via the kNN tables
- `unet`: TetUNet (resblocks, attention, U-ViT skips)
- `prune`: lossless pruning of the hierarchy for a training set
- `process`, `train`, `sample`: the diffusion process, training and sampling

Submodules are imported on first use (``from tetrapipe.diffusion.unet import TetUNet``), so
importing this package costs nothing.
"""
