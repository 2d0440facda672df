CREATE TABLE tablets (
        id INTEGER PRIMARY KEY,
        museum_number TEXT,
        p_number TEXT,
        doc TEXT NOT NULL,
        updated TEXT NOT NULL
     );
     CREATE INDEX tablets_museum ON tablets(museum_number);
     CREATE INDEX tablets_p ON tablets(p_number);
     CREATE TABLE sides (
        id INTEGER PRIMARY KEY,
        tablet_id INTEGER NOT NULL REFERENCES tablets(id),
        doc TEXT NOT NULL,
        updated TEXT NOT NULL
     );
     CREATE TABLE captures (
        id INTEGER PRIMARY KEY,
        side_id INTEGER NOT NULL REFERENCES sides(id),
        doc TEXT NOT NULL,
        updated TEXT NOT NULL
     );
     CREATE TABLE annotations (
        id INTEGER PRIMARY KEY,
        side_id INTEGER NOT NULL REFERENCES sides(id),
        text TEXT,
        doc TEXT NOT NULL,
        updated TEXT NOT NULL
     );
     CREATE INDEX annotations_side ON annotations(side_id);
     CREATE TABLE history (
        id INTEGER PRIMARY KEY,
        table_name TEXT NOT NULL,
        row_id INTEGER NOT NULL,
        action TEXT NOT NULL,
        old_doc TEXT,
        new_doc TEXT,
        author TEXT,
        at TEXT NOT NULL
     );
     CREATE INDEX history_row ON history(table_name, row_id);
