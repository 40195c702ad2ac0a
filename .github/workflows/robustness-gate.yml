# Robustness gate: the Level-1 suite in 4 shards, then one merged report and verdict.
# Exit codes of `harness`: 0 pass, 1 a robustness gate failed, 2 error.
name: robustness-gate

on:
  pull_request:
  workflow_dispatch:

env:
  SUITE: suites/level1.toml
  # The checkpoint under test and its T5 tokenizer.json; fetch both in the "Checkpoint" step.
  MODEL: model.safetensors
  HARNESS_TOKENIZER: tokenizer.json
  CARGO_TERM_COLOR: always

jobs:
  gate:
    name: gate (shard ${{ matrix.shard }}/4)
    runs-on: ubuntu-latest
    timeout-minutes: 360
    strategy:
      fail-fast: false
      matrix:
        shard: [1, 2, 3, 4]
    steps:
      - uses: actions/checkout@v4
      - uses: dtolnay/rust-toolchain@stable
      - uses: Swatinem/rust-cache@v2
      - name: Build
        run: cargo build --release --locked --bin harness
      - name: Checkpoint
        run: |
          # Replace with your own download (release asset, model registry, cache...).
          test -f "$MODEL" || { echo "no checkpoint at $MODEL"; exit 2; }
          test -f "$HARNESS_TOKENIZER" || { echo "no tokenizer at $HARNESS_TOKENIZER"; exit 2; }
      - name: Run shard
        run: |
          set +e
          ./target/release/harness check "$MODEL" --suite "$SUITE" \
            --shard ${{ matrix.shard }}/4 --out out/
          rc=$?
          echo "harness check exit $rc"
          # A shard sees only its slice: the gate is decided after the merge. Errors stop here.
          if [ "$rc" -eq 2 ]; then exit 2; fi
      - name: Upload shard outputs
        if: ${{ !cancelled() }}
        uses: actions/upload-artifact@v4
        with:
          name: shard-${{ matrix.shard }}
          path: out/
          if-no-files-found: error

  merge:
    needs: gate
    # Merge even when a shard failed: a missing shard then shows up as an error (exit 2).
    if: ${{ !cancelled() }}
    runs-on: ubuntu-latest
    permissions:
      contents: read
      checks: write
    steps:
      - uses: actions/checkout@v4
      - uses: dtolnay/rust-toolchain@stable
      - uses: Swatinem/rust-cache@v2
      - name: Build
        run: cargo build --release --locked --bin harness
      - uses: actions/download-artifact@v4
        with:
          pattern: shard-*
          path: shards/
      - name: Merge
        id: merge
        run: |
          set +e
          ./target/release/harness merge --suite "$SUITE" --out out/ shards/shard-*/
          rc=$?
          echo "rc=$rc" >> "$GITHUB_OUTPUT"
          cat out/report.md >> "$GITHUB_STEP_SUMMARY" || true
      - name: Publish JUnit
        if: ${{ !cancelled() }}
        uses: mikepenz/action-junit-report@v4
        with:
          report_paths: out/junit.xml
          check_name: robustness gate
          include_passed: true
      - name: Upload merged report
        if: ${{ !cancelled() }}
        uses: actions/upload-artifact@v4
        with:
          name: robustness-report
          path: out/
      - name: Verdict
        run: |
          rc=${{ steps.merge.outputs.rc }}
          case "$rc" in
            0) echo "robustness gate passed" ;;
            1) echo "::error::robustness regressed (a gate failed; see report.md)"; exit 1 ;;
            *) echo "::error::robustness gate error (exit $rc)"; exit 2 ;;
          esac
