"""Raw on-disk formats shared by the synthetic world, the converters and the deploy recorder.

* :mod:`umibridge.formats.egodex` - EgoDex ``<i>.hdf5`` + ``<i>.mp4`` writer helpers.
* :mod:`umibridge.formats.umi_zarr` - HiFi-UMI ``dataset.zarr.zip`` (UMI ReplayBuffer) writer.
* :mod:`umibridge.formats.marvin_teleop` - Marvin teleop HDF5 writer AND reader.

The contracts are docs/formats/raw_layouts.md and docs/formats/marvin_teleop.md.
"""
