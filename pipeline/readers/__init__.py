"""One reader module per mesh format, as trimesh's `exchange/` (issue 25): `obj` (OBJ + MTL),
`off`, `trimesh_formats` (GLB / glTF, PLY, STL), `counts` (element counts before reading) and
`base` (what they share). Each reader is ``read(path, data, assets, cfg, warnings) ->
RawMesh``; tetrapipe.pipeline.ingest picks one by suffix and cleans what it returns."""
