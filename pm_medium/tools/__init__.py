"""Tools built on the plugins: voxelisation, comparison against grids, rendering in passes,
EXR I/O and the command lines (pm-render, pm-voxelize, pm-compare, pm-animate, pm-demo)."""
