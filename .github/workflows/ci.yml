# The project's own CI: exactly the README's test command (also `.ci/run`).
name: ci

on:
  push:
  pull_request:

jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 60
    steps:
      - uses: actions/checkout@v4
      - uses: dtolnay/rust-toolchain@stable
        with:
          components: rustfmt, clippy
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - uses: Swatinem/rust-cache@v2
      - name: Format and lints
        run: cargo fmt --check && cargo clippy --release --all-targets -- -D warnings
      - name: Tests
        run: bash .ci/run
