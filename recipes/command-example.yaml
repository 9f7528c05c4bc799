# Your own programs in the DAG: the engine's `command` kind, here three awk scripts from
# data/demo/ (a manifest-like table, a strided pick, a Markdown report).
#   cargo run --release -- run recipes/command-example.yaml
name: command-example
# Relative to this file: the datasets land in work/command-example/ at the repository root.
workdir: ../work/command-example
# Passed to stages that draw random numbers ({seed} below); part of their fingerprint.
seed: 7
stages:
  # A manifest-like table: 6 scenes x 40 frames, one part per scene (a killed run resumes
  # per scene). `output: csv` turns the program's CSV into the Parquet dataset `frames.out`.
  frames:
    kind: command
    with:
      output: csv
      parts: 6
      argv: [sh, -c, "awk -v s={part} -v seed={seed} -f ../data/demo/frames.awk > {output}"]
      # The script's content is part of the fingerprint: edit it and `frames` reruns.
      files: [../data/demo/frames.awk]
  # Every 5th sharp frame. `{input.frames:csv}` hands the upstream dataset over as one CSV.
  strided:
    kind: command
    inputs: {frames: frames}
    with:
      output: csv
      argv: [sh, -c, "awk -F, -f ../data/demo/stride.awk {input.frames:csv} > {output}"]
      files: [../data/demo/stride.awk]
  # A folder output: its files become artifacts (work/demo/report/files/report.md) and the
  # dataset `report.out` lists them.
  report:
    kind: command
    inputs: {picked: strided}
    with:
      output: dir
      argv: [sh, -c, "awk -F, -f ../data/demo/report.awk {input.picked:csv} > {output}/report.md"]
      files: [../data/demo/report.awk]
