// What the Node checks share: an @mcap/core indexed reader over a file on disk, with zstd chunks.
import { McapIndexedReader } from "@mcap/core";
import { decompress } from "fzstd";

export const decompressHandlers = {
  zstd: (data, size) => decompress(data, new Uint8Array(Number(size))),
};

// The indexed reader of an open file handle (node:fs/promises); the caller closes the handle.
export async function indexedReader(handle) {
  const readable = {
    size: async () => BigInt((await handle.stat()).size),
    read: async (offset, length) => {
      const buffer = new Uint8Array(Number(length));
      await handle.read(buffer, 0, Number(length), Number(offset));
      return buffer;
    },
  };
  return McapIndexedReader.Initialize({ readable, decompressHandlers });
}
