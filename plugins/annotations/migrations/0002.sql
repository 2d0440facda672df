ALTER TABLE tablets ADD COLUMN collection_number TEXT;
     ALTER TABLE tablets ADD COLUMN publication TEXT;
     UPDATE tablets SET collection_number = json_extract(doc, '$.collection_number'),
                        publication = json_extract(doc, '$.publication');
     CREATE INDEX tablets_collection ON tablets(collection_number);
     ALTER TABLE sides ADD COLUMN source TEXT;
     UPDATE sides SET doc = json_set(doc, '$.source', 'urn:uuid:' || substr(r.h, 1, 8) || '-'
            || substr(r.h, 9, 4) || '-4' || substr(r.h, 14, 3) || '-a' || substr(r.h, 18, 3) || '-'
            || substr(r.h, 21, 12))
        FROM (SELECT id, lower(hex(randomblob(16))) AS h FROM sides) AS r
        WHERE sides.id = r.id AND json_extract(sides.doc, '$.source') IS NULL;
     UPDATE sides SET source = json_extract(doc, '$.source');
     CREATE INDEX sides_source ON sides(source);
     CREATE INDEX sides_tablet ON sides(tablet_id);
     CREATE INDEX captures_side ON captures(side_id);
     ALTER TABLE annotations ADD COLUMN w3c_id TEXT;
     UPDATE annotations SET doc = json_set(doc, '$.w3c_id', 'urn:uuid:' || substr(r.h, 1, 8) || '-'
            || substr(r.h, 9, 4) || '-4' || substr(r.h, 14, 3) || '-a' || substr(r.h, 18, 3) || '-'
            || substr(r.h, 21, 12))
        FROM (SELECT id, lower(hex(randomblob(16))) AS h FROM annotations) AS r
        WHERE annotations.id = r.id AND json_extract(annotations.doc, '$.w3c_id') IS NULL;
     UPDATE annotations SET w3c_id = json_extract(doc, '$.w3c_id');
     CREATE UNIQUE INDEX annotations_w3c ON annotations(w3c_id);
