# The TypeScript client, generated from ../proto by protoc-gen-es (offline: a local
# plugin from node_modules, no remote plugins). Output is not committed (.gitignore).
version: v2
plugins:
  - local: protoc-gen-es
    out: src/gen
    opt:
      - target=ts
      - import_extension=none
clean: true
