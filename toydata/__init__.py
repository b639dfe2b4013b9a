"""Test and demo data, outside the library layers: the bundled toy ShapeNet-v2 tree, the
procedural categories (airplane, car, chair, motorbike) and pymeshlab's sample meshes
(`tetrapipe.toydata.toy`). It may import tetrapipe.pipeline; pipeline, fitting and
diffusion never import it (import-linter); flows (the pytest plugin, `tetrapipe toy`,
`tetrapipe demo`), tests and bench do."""
