"""avblip_tools: Python-side helpers for the avblip Rust engine (golden outputs, tokenizer files).

Nothing here is needed by `cargo test`; the files these tools write are committed under tests/fixtures/.
"""

__version__ = "0.1.0"
