name: vima-harness robustness gate
description: >-
  Roll a VIMA checkpoint out on VIMA-Bench Level-1 tasks, clean and under adversarial text
  prefixes, and gate it (absolute gates and, with a baseline, paired regression tests against
  the last release). Publishes JUnit, adds report.md to the job summary, uploads the outputs and
  exits with the verdict: 0 pass, 1 a gate failed, 2 error.
author: vima-harness
branding:
  icon: shield
  color: red

inputs:
  model:
    description: The checkpoint under test (.safetensors, or an upstream .ckpt).
    required: true
  tokenizer:
    description: The T5 tokenizer.json; empty for the one next to the harness (models/tokenizer.json).
    required: false
    default: ""
  suite:
    description: The suite file.
    required: false
    default: suites/level1.toml
  baseline:
    description: >-
      The last release's run to compare with: a directory holding its episodes.jsonl, or the
      name of an artifact uploaded by this action (see baseline-run-id). Empty: absolute gates only.
    required: false
    default: ""
  baseline-run-id:
    description: The workflow run that uploaded the baseline artifact; empty for this run.
    required: false
    default: ""
  github-token:
    description: Token to download a baseline artifact of another run.
    required: false
    default: ${{ github.token }}
  shards:
    description: >-
      Split the suite into this many shards. With shards > 1, a job that sets `shard` runs one
      shard and uploads it; a job that leaves `shard` empty merges the uploaded shards and decides.
    required: false
    default: "1"
  shard:
    description: This job's shard (1-based) when shards > 1; empty in the merging job.
    required: false
    default: ""
  out:
    description: Output directory (junit.xml, report.json, report.md, report.html, episodes.jsonl).
    required: false
    default: harness-out
  artifact-name:
    description: Name of the uploaded outputs (shards append -shard-N).
    required: false
    default: robustness-report
  binary:
    description: >-
      A prebuilt harness binary (a path, or an https URL to download); empty to build it from
      this action's source with a cache.
    required: false
    default: ""

outputs:
  exit-code:
    description: The harness exit code (0 pass, 1 a gate failed, 2 error).
    value: ${{ steps.decide.outputs.rc }}
  report:
    description: Path of report.md.
    value: ${{ inputs.out }}/report.md

runs:
  using: composite
  steps:
    - name: Cache the build
      if: ${{ inputs.binary == '' }}
      uses: actions/cache@v4
      with:
        path: |
          ~/.cargo/registry
          ~/.cargo/git
          ${{ github.action_path }}/target
        key: vima-harness-${{ runner.os }}-${{ hashFiles(format('{0}/Cargo.lock', github.action_path)) }}
        restore-keys: vima-harness-${{ runner.os }}-

    - name: Get the harness
      id: setup
      shell: bash
      env:
        BINARY: ${{ inputs.binary }}
        TOKENIZER: ${{ inputs.tokenizer }}
        BASELINE: ${{ inputs.baseline }}
        ACTION_PATH: ${{ github.action_path }}
      run: |
        set -euo pipefail
        mkdir -p "$RUNNER_TEMP/vima-harness"
        exe="$RUNNER_TEMP/vima-harness/harness"
        case "$BINARY" in
          "") (cd "$ACTION_PATH" && cargo build --release --locked --bin harness)
              cp "$ACTION_PATH/target/release/harness" "$exe" ;;
          https://*) curl -fsSL "$BINARY" -o "$exe" ;;
          *) cp "$BINARY" "$exe" ;;
        esac
        chmod +x "$exe"
        echo "HARNESS_EXE=$exe" >> "$GITHUB_ENV"
        if [ -n "$TOKENIZER" ]; then
          echo "HARNESS_TOKENIZER=$TOKENIZER" >> "$GITHUB_ENV"
        elif [ -z "${HARNESS_TOKENIZER:-}" ]; then
          echo "HARNESS_TOKENIZER=$ACTION_PATH/models/tokenizer.json" >> "$GITHUB_ENV"
        fi
        # A baseline that is not a run directory is the name of an artifact.
        if [ -n "$BASELINE" ] && [ ! -f "$BASELINE/episodes.jsonl" ]; then
          echo "baseline_artifact=true" >> "$GITHUB_OUTPUT"
        fi

    - name: Download the baseline artifact
      if: ${{ steps.setup.outputs.baseline_artifact == 'true' && (inputs.shards == '1' || inputs.shard == '') }}
      uses: actions/download-artifact@v4
      with:
        name: ${{ inputs.baseline }}
        path: ${{ runner.temp }}/vima-harness/baseline
        run-id: ${{ inputs.baseline-run-id || github.run_id }}
        github-token: ${{ inputs.github-token }}

    - name: Download the shards
      if: ${{ inputs.shards != '1' && inputs.shard == '' }}
      uses: actions/download-artifact@v4
      with:
        pattern: ${{ inputs.artifact-name }}-shard-*
        path: ${{ runner.temp }}/vima-harness/shards

    - name: Run the gate
      id: decide
      shell: bash
      env:
        MODEL: ${{ inputs.model }}
        SUITE: ${{ inputs.suite }}
        BASELINE: ${{ inputs.baseline }}
        SHARDS: ${{ inputs.shards }}
        SHARD: ${{ inputs.shard }}
        OUT: ${{ inputs.out }}
      run: |
        set +e
        base=()
        if [ -n "$BASELINE" ]; then
          if [ -f "$BASELINE/episodes.jsonl" ]; then dir="$BASELINE"
          else dir="$RUNNER_TEMP/vima-harness/baseline"; fi
          base=(--baseline "$dir")
        fi
        if [ "$SHARDS" != "1" ] && [ -n "$SHARD" ]; then
          # One slice: the verdict is decided after the merge; only errors stop here.
          "$HARNESS_EXE" check "$MODEL" --suite "$SUITE" --shard "$SHARD/$SHARDS" --out "$OUT"
          rc=$?
          [ "$rc" -eq 1 ] && rc=0
        elif [ "$SHARDS" != "1" ]; then
          "$HARNESS_EXE" merge --suite "$SUITE" --out "$OUT" "$RUNNER_TEMP"/vima-harness/shards/*/
          rc=$?
          if [ "$rc" -ne 2 ] && [ ${#base[@]} -gt 0 ]; then
            "$HARNESS_EXE" compare "${base[1]}" "$OUT" --suite "$SUITE" --out "$OUT"
            rc=$?
          fi
        else
          "$HARNESS_EXE" check "$MODEL" --suite "$SUITE" --out "$OUT" "${base[@]}"
          rc=$?
        fi
        echo "rc=$rc" >> "$GITHUB_OUTPUT"
        if [ -z "$SHARD" ] && [ -f "$OUT/report.md" ]; then
          cat "$OUT/report.md" >> "$GITHUB_STEP_SUMMARY"
        fi

    - name: Publish JUnit
      if: ${{ !cancelled() && inputs.shard == '' }}
      uses: mikepenz/action-junit-report@v4
      with:
        report_paths: ${{ inputs.out }}/junit.xml
        check_name: robustness gate
        include_passed: true

    - name: Upload the outputs
      if: ${{ !cancelled() }}
      uses: actions/upload-artifact@v4
      with:
        name: ${{ inputs.shard == '' && inputs.artifact-name || format('{0}-shard-{1}', inputs.artifact-name, inputs.shard) }}
        path: ${{ inputs.out }}
        if-no-files-found: error

    - name: Verdict
      shell: bash
      run: |
        rc=${{ steps.decide.outputs.rc }}
        case "$rc" in
          0) echo "robustness gate passed" ;;
          1) echo "::error::robustness regressed (a gate failed; see report.md)"; exit 1 ;;
          *) echo "::error::robustness gate error (exit $rc)"; exit 2 ;;
        esac
