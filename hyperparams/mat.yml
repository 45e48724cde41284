# mat: MAT with agents acting in index order; transformer.yml holds its settings.
inherit: transformer
