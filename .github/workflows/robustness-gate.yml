# Example: gate a candidate checkpoint against the last release with the reusable action
# (action.yml at the repository root; elsewhere write `uses: OWNER/vima-harness@v1`).
# Four jobs run a shard each; one more merges them, compares with the baseline and decides.
# Exit codes: 0 pass, 1 a robustness gate failed, 2 error.
name: robustness-gate

on:
  pull_request:
  workflow_dispatch:

env:
  # The checkpoint under test; fetch it in the "Checkpoint" step.
  MODEL: model.safetensors

jobs:
  shard:
    name: shard ${{ matrix.shard }}/4
    runs-on: ubuntu-latest
    timeout-minutes: 360
    strategy:
      fail-fast: false
      matrix:
        shard: [1, 2, 3, 4]
    steps:
      - uses: actions/checkout@v4
      - name: Checkpoint
        run: |
          # Replace with your own download (release asset, model registry, cache...).
          test -f "$MODEL" || { echo "no checkpoint at $MODEL"; exit 2; }
      - uses: ./
        with:
          model: ${{ env.MODEL }}
          suite: suites/level1.toml
          shards: 4
          shard: ${{ matrix.shard }}

  gate:
    needs: shard
    # Decide even when a shard failed: a missing shard is then an error (exit 2).
    if: ${{ !cancelled() }}
    runs-on: ubuntu-latest
    permissions:
      contents: read
      checks: write
      actions: read
    steps:
      - uses: actions/checkout@v4
      - uses: ./
        with:
          model: ${{ env.MODEL }}
          suite: suites/level1.toml
          shards: 4
          # The last release's merged run, uploaded by this action as an artifact of the
          # release workflow; or a directory with its episodes.jsonl.
          baseline: robustness-report-release
          baseline-run-id: ${{ vars.RELEASE_GATE_RUN_ID }}
