"""Surface operations on level sets and meshes: marching cubes, mesh options, smoothing, attribute transfer, rendering."""
