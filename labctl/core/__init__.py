"""What every layer of labctl may import: errors, the bench-file schema and validator,
the HDF5 run store and bench state, the wave model and maps, the scan-file adapter.

Nothing here imports the CLI, the drivers, the procedures or the simulator.
"""
