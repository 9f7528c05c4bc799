# A Markdown summary of the kept frames per scene. Input: the CSV of `strided`.
NR == 1 { next }
{ kept[$2]++; total++ }
END {
  print "# demo report\n"
  print "| scene | frames kept |"
  print "|---|---|"
  n = asorti_fallback(kept, names)
  for (i = 1; i <= n; i++) printf "| %s | %d |\n", names[i], kept[names[i]]
  printf "\n%d frames kept in %d scenes\n", total, n
}
# Portable sort of the keys (mawk has no asorti).
function asorti_fallback(a, out,    k, n, i, j, t) {
  n = 0
  for (k in a) out[++n] = k
  for (i = 2; i <= n; i++) { t = out[i]; for (j = i - 1; j >= 1 && out[j] > t; j--) out[j + 1] = out[j]; out[j + 1] = t }
  return n
}
