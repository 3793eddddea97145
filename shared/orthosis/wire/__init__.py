"""The wire contract: Zenoh key expressions, typed message schemas and which schema travels on
which topic. Strings and schemas only; the core never touches Zenoh."""
