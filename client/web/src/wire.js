// Frames of proto/flatcloud.proto (the single source of truth, parsed as it is by
// protobufjs): bytes to plain objects by the schema's own field names, and back.
import protobuf from 'protobufjs';

export const PROTOCOL_VERSION = 1;

/** The Frame type of a schema's text (the page bundles proto/flatcloud.proto as text). */
export function frameCodec(schemaText) {
  const root = protobuf.parse(schemaText, { keepCase: true }).root.resolveAll();   // resolves proto3's packed encoding
  const Frame = root.lookupType('flatcloud.v1.Frame');
  return {
    Frame,
    /** One Frame's bytes to {body, message}: `body` names the oneof field set, every field present. */
    decode(bytes) {
      let msg;
      try {
        msg = Frame.decode(bytes);
      } catch (e) {
        throw Object.assign(new Error(`not a Frame: ${e.message}`), { code: 'BAD_FRAME' });
      }
      const obj = Frame.toObject(msg, { longs: Number, enums: String, bytes: Uint8Array, defaults: true, oneofs: true });
      if (!obj.body) throw Object.assign(new Error('a Frame with no message in it'), { code: 'BAD_FRAME' });
      return { body: obj.body, message: obj[obj.body] };
    },
    /** {body: message} to bytes; fields equal to their proto3 default are left out (deterministic, as Python writes them). */
    encode(body, message) {
      const field = Frame.fields[body];
      if (!field) throw new Error(`cannot encode ${body}: not a body of Frame`);
      const obj = { [body]: stripDefaults(field.resolvedType, message) };
      const err = Frame.verify(Frame.fromObject(obj));
      if (err) throw new Error(`cannot encode ${body}: ${err}`);
      return Frame.encode(Frame.fromObject(obj)).finish();
    },
  };
}

/** ``value`` without the fields proto3 would not write: zero, empty, false, unset, and an enum's zero value (by the schema). */
function stripDefaults(type, value) {
  const out = {};
  for (const [k, v] of Object.entries(value)) {
    if (v === '' || v === 0 || v === false || v === null || v === undefined) continue;
    if ((Array.isArray(v) || v instanceof Uint8Array) && v.length === 0) continue;
    const field = type && type.fields ? type.fields[k] : undefined;
    const sub = field ? field.resolvedType : null;
    if (sub instanceof protobuf.Enum && !field.repeated && sub.values[v] === 0) continue;
    out[k] = (v && typeof v === 'object' && !Array.isArray(v) && !(v instanceof Uint8Array)) ? stripDefaults(sub, v) : v;
  }
  return out;
}
