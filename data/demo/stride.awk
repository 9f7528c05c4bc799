# Keeps every 5th frame unless it is blurry (sharpness below 0.2). Input: the CSV of `frames`.
NR == 1 { print; next }
$4 % 5 == 0 && $5 >= 0.2 { print }
