"""What every layer of labctl may import: errors, the bench-file schema and validator (with
the FPGA's documented limits), the HDF5 run store, bench state and JSON conversion, the wave
model and maps, the scan-file adapter.

Nothing here imports the CLI, the drivers, the procedures or the simulator.
"""
