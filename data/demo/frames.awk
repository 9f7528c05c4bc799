# One scene of the demo manifest: `s` is the scene (the part index), `seed` the recipe seed.
# Columns: image path, scene id, dataset, frame index, a per-frame sharpness score in [0, 1).
BEGIN {
  srand(seed * 1000 + s)
  print "image,scene,dataset,frame,sharpness"
  for (i = 0; i < 40; i++)
    printf "scene%02d/%04d.png,scene%02d,demo,%d,%.3f\n", s, i, s, i, rand()
}
